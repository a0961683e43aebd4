# All four instruments on the protocol emulators at the vendors' default ports, as started by
# `bsdf-bench emulate` (the tracker's port 700 needs root; otherwise start the emulators with
# --port and edit the addresses, or use the addresses `bsdf-bench emulate --json` prints).
name: emulators
visa_library: "@py"
instruments:
  tracker:
    driver: leica-emscon
    address: "TCPIP0::127.0.0.1::700::SOCKET"
  robot:
    driver: ur
    address: "TCPIP0::127.0.0.1::29999::SOCKET"
  stage:
    driver: esp301
    address: "TCPIP0::127.0.0.1::5001::SOCKET"
  radiometer:
    driver: keithley6485
    address: "TCPIP0::127.0.0.1::5025::SOCKET"
