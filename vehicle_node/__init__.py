"""The vehicle process."""
from protocol.process import Console

CONSOLE = Console("vehicle-node")
