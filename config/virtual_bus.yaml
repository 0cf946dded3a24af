# Virtual Dynamixel bus (requbis_sim.virtual_bus), read with `virtual_bus --config THIS`.
# Not a ROS node: the ros__parameters layout only keeps this file like the others in config/.
# Command-line flags override these values. One virtual_bus process emulates one adapter
# (one pty): `--snake snake_a` takes snake_a's servos and link, `--snake both` (default)
# puts all 14 servos on one bus.
virtual_bus:
  ros__parameters:
    baudrate: 1000000          # bus rate; only the wire-timing model and baud matching use it
    wire_timing: false         # true: replies delayed by bytes at 10 bits + return delay + USB
    usb_latency_ms: 1.0        # with wire_timing: FTDI latency timer (ROBOTIS udev rule: 1 ms)
    usb_latency_model: timer   # timer: at the next FTDI timer tick; fixed: the whole latency
    return_delay_time: 250     # initial register 5 of every servo, 2 us a unit (factory 250)
    mx_factory_baud: false     # true: the MX-28s keep baud register 34 (57600): silent at 1 Mbps
    checksum_error_reply: true # false: drop packets with a bad checksum instead of error 0x10
    snakes:
      snake_a:
        link: /tmp/ttyREQUBIS_A
        ids: [1, 2, 3, 4, 5, 6, 7]
        models: [MX-28, AX-12A, AX-12A, AX-12A, AX-12A, AX-12A, MX-28]
      snake_b:
        link: /tmp/ttyREQUBIS_B
        ids: [8, 9, 10, 11, 12, 13, 14]
        models: [MX-28, AX-12A, AX-12A, AX-12A, AX-12A, AX-12A, MX-28]
