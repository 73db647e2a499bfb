"""What drives the node from outside: the host side of the 0x0E5 protocol, PIL and HIL rigs."""
