"""The infrastructure (roadside) process."""
from protocol.process import Console

CONSOLE = Console("infra-node")
