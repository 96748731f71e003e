"""CSI sensors: the UDP protocol, a simulated sensor server, the host client, and serial sensors on Espressif's
stock console_test firmware (console.py, console_port.py)."""
