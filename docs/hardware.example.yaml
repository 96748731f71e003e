# Real hardware for `collect --hardware docs/hardware.example.yaml` (copy and edit).
# Without --hardware everything is simulated. Sensor ids must match the grid's room.sensors ids.
sensors:
  - {id: 1, host: 192.168.4.11, port: 5000}     # ESP32-S3 running the CiUAV sensor protocol over UDP
  - {id: 2, host: 192.168.4.12, port: 5000}
  - {id: 3, serial: /dev/ttyUSB0, baud: 921600}  # or a sensor on USB printing esp-csi lines
tello:
  host: 192.168.10.1                             # the Tello's own access point address
