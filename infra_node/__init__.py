"""The infrastructure (roadside) process."""
