# Real hardware for `collect --hardware FILE` (copy, edit, then `collect --check --hardware FILE`).
# docs/hardware.md explains every key. Without --hardware everything is simulated.
# Sensor ids must match the grid's room.sensors ids.

network:                       # the access point the serial sensors join, and whose frames they measure
  topology: direct             # direct: the Tello's own AP (the drone answers the sensors' pings)
                               # router: a router the Tello EDU joined with the SDK command `ap SSID PASS`
  ssid: TELLO-5A3CE1           # the Tello's AP is named after the last 3 bytes of its MAC
  password: ""                 # empty: an open network (the Tello's AP); else 8..63 characters
  drone_mac: auto              # auto (direct only): the AP's MAC, learned when the sensors join

sensors:
  # ESP32-S3 boards on Espressif's stock esp-radar console_test firmware, on USB
  - {id: 1, serial: /dev/ttyUSB0}                # baud defaults to 2000000, console_test's console speed
  - {id: 2, serial: /dev/ttyUSB1, baud: 2000000}
  # a sensor speaking the UDP protocol of docs/sensor-protocol.md (what the simulated sensors speak;
  # no stock firmware does), mixed freely with serial ones
  - {id: 3, host: 192.168.10.13, port: 5000}

console:                       # optional: how the host drives console_test (these are the defaults)
  join: wifi_config            # wifi_config (what Espressif's desktop tool sends) or sta (older builds)
  output_type: LLFT            # console_test's name for the LLTF output (newer builds may spell it LLTF)
  boot_timeout_s: 10
  join_timeout_s: 15
  csi_timeout_s: 3

tello:
  host: 192.168.10.1           # direct: the Tello's own address; router: its address on the router
