"""The flow service: ``python -m services.flow`` serves POST /flow over a dance.flow backend."""
