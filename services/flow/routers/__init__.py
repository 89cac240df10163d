"""The flow service's resources."""
