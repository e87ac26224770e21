"""Status bits a plant reports (the STATE frame's `status` field, /plant/state `status`).

Kept apart from the model and the wire so each can import them without the other: the
controller process reads them from frames and must not load the plant model.
"""

STATUS_WATCHDOG = 1 << 0        # the plant's watchdog closed the valve
STATUS_END_STOP_LOW = 1 << 1    # piston at the retracted end stop
STATUS_END_STOP_HIGH = 1 << 2   # piston at the extended end stop
STATUS_PRESSURE_LIMIT = 1 << 3  # |P_L| at the supply pressure
STATUS_DRIVER_FAULT = 1 << 4    # the plant driver reports a fault
STATUS_ALL = (STATUS_WATCHDOG | STATUS_END_STOP_LOW | STATUS_END_STOP_HIGH
              | STATUS_PRESSURE_LIMIT | STATUS_DRIVER_FAULT)
