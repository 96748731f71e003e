"""CSI sensors: the UDP protocol, a simulated sensor server, the host client, and a USB serial transport."""
