"""The reward service's resources."""
