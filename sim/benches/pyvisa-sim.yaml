# The text-protocol instruments on the packaged pyvisa-sim files (static simulation: a move is
# instant, readings are random within a range). For testers: `bsdf-bench instruments --bench
# pyvisa-sim`. The tracker (emScon, binary) and the robot (RTDE, binary) cannot be described in
# pyvisa-sim; run them on the emulators (emulators.yaml).
name: pyvisa-sim
instruments:
  stage:
    driver: esp301
    address: "TCPIP0::127.0.0.1::5001::SOCKET"
    options: {visa_library: "packaged:esp301"}
  radiometer:
    driver: keithley6485
    address: "TCPIP0::127.0.0.1::5025::SOCKET"
    options: {visa_library: "packaged:keithley6485"}
