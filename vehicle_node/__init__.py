"""The vehicle process."""
