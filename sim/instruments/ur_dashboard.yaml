# pyvisa-sim instrument file: Universal Robots e-Series Dashboard server (TCP 29999, ASCII, LF
# both ways). Reply strings as the real server's (protocols.md 2.1, UR Client Library).
# Static by nature: NO connect banner (pyvisa-sim cannot send unsolicited data, so open the
# driver/DashboardClient with expect_banner=False), "power on" / "brake release" change nothing
# (robotmode always answers RUNNING on the first resource), no timing, no motion. Only the
# Dashboard exists here: URScript (30002) and RTDE (30004, binary) need the emulator
# (sim.emulators.ur). Unknown commands answer "could not understand" (the real server appends
# the command in quotes [U]).
# Resources:
#   TCPIP0::127.0.0.1::29999::SOCKET  a powered, running robot, safety NORMAL
#   TCPIP0::127.0.0.2::29999::SOCKET  the same robot in a protective stop (unlock is refused
#                                     with the real controller's 5 s message)
#   TCPIP0::127.0.0.3::29999::SOCKET  a robot powered off (robotmode POWER_OFF)
spec: "1.1"
devices:
  ur_dashboard:
    eom: &eom
      TCPIP SOCKET: {q: "\n", r: "\n"}
    error: &error
      response:
        command_error: "could not understand"
    dialogues: &common
      - {q: "PolyscopeVersion", r: "URSoftware 5.11.1.108318 (Dec 07 2021)"}
      - {q: "get serial number", r: "20205500001"}
      - {q: "is in remote control", r: "true"}
      - {q: "power on", r: "Powering on"}
      - {q: "power off", r: "Powering off"}
      - {q: "brake release", r: "Brake releasing"}
      - {q: "close safety popup", r: "closing safety popup"}
      - {q: "close popup", r: "closing popup"}
      - {q: "stop", r: "Stopped"}
      - {q: "running", r: "Program running: false"}
      - {q: "programState", r: "STOPPED <unnamed>"}
      - {q: "restart safety", r: "Restarting safety"}
      - {q: "quit", r: "Disconnected"}
    properties:
      robotmode: &robotmode
        default: "RUNNING"
        getter: {q: "robotmode", r: "Robotmode: {:s}"}
        specs: {type: str}
      safetymode: &safetymode
        default: "NORMAL"
        getter: {q: "safetymode", r: "Safetymode: {:s}"}
        specs: {type: str}
      safetystatus: &safetystatus
        default: "NORMAL"
        getter: {q: "safetystatus", r: "Safetystatus: {:s}"}
        specs: {type: str}
      unlock: &unlock
        default: "Protective stop releasing"
        getter: {q: "unlock protective stop", r: "{:s}"}
        specs: {type: str}
  ur_dashboard_protective_stop:
    eom: *eom
    error: *error
    dialogues: *common
    properties:
      robotmode: *robotmode
      safetymode:
        default: "PROTECTIVE_STOP"
        getter: {q: "safetymode", r: "Safetymode: {:s}"}
        specs: {type: str}
      safetystatus:
        default: "PROTECTIVE_STOP"
        getter: {q: "safetystatus", r: "Safetystatus: {:s}"}
        specs: {type: str}
      unlock:
        default: "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking"
        getter: {q: "unlock protective stop", r: "{:s}"}
        specs: {type: str}
  ur_dashboard_power_off:
    eom: *eom
    error: *error
    dialogues: *common
    properties:
      robotmode:
        default: "POWER_OFF"
        getter: {q: "robotmode", r: "Robotmode: {:s}"}
        specs: {type: str}
      safetymode: *safetymode
      safetystatus: *safetystatus
      unlock: *unlock
resources:
  TCPIP0::127.0.0.1::29999::SOCKET: {device: ur_dashboard}
  TCPIP0::127.0.0.2::29999::SOCKET: {device: ur_dashboard_protective_stop}
  TCPIP0::127.0.0.3::29999::SOCKET: {device: ur_dashboard_power_off}
