# Parameters of the driver node on the real robot (backend dynamixel), shared by both snakes;
# each driver gets its own `snake`, namespace and `port` on the command line:
#   ros2 run requbis_ros driver --ros-args --params-file config/driver_dynamixel.yaml \
#       -r __ns:=/snake_a -p snake:=snake_a -p port:=/dev/ttyUSB0
# (without ros2: install/requbis_ros/lib/requbis_ros/driver --ros-args ...). Against the
# virtual bus: port:=/tmp/ttyREQUBIS_A (see `virtual_bus --help`).
/**:
  ros__parameters:
    backend: dynamixel
    rate: 100.0                 # Hz control ticks: READ (AX), BULK_READ (MX), one SYNC_WRITE
    autostart: true             # configure + activate at start (false: use ros2 lifecycle set)
    baud_rate: 1000000
    servos: ""                  # servo table YAML; "" = config/servos.yaml of the package
    latency_timer: 16.0         # ms USB latency the timeouts assume (1.0 with the FTDI udev rule)
    return_delay_time: 0        # wanted servo return delay (2 us units; factory 250 = 500 us)
    status_return_level: 2      # wanted status return level (1: writes unacknowledged)
    set_servo_settings: true    # write the two above to EEPROM when they differ
    ping_retries: 3             # PINGs per servo at configure before it counts as missing
    read_retries: 1             # re-reads of a damaged reply within a cycle
    drop_after: 3               # cycles without a reply before a servo leaves the loop
    reprobe_period: 1.0         # s between PINGs of a dropped servo
    reconnect_max_backoff: 2.0  # s, longest wait between reconnect attempts of a lost port
    busy_wait: 0.0              # us of polling the port before a reply is due (0 = select only)
    attachment_port: ""         # the attachment board (Atmega2560), e.g. /dev/ttyACM0; "" = none
    diagnostics_rate: 1.0       # /diagnostics messages per second (wall; and at once on a change)
