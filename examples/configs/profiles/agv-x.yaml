# AGV-X: the register map of one robot model, written once and used by every AGV-X device.
# The register map decodes raw values (table, address, type, orders, bits); the state and
# telemetry mappings give them meaning (units, scale, enum maps), in the shared mapping language.
description: AGV-X over Modbus TCP (see examples/robots/modbus_agv.py)
byte_order: big
word_order: big
max_gap: 8

registers:
  x:            {table: input_registers, address: 0, type: int32}
  y:            {table: input_registers, address: 2, type: int32}
  heading:      {table: input_registers, address: 4, type: int16}
  battery:      {table: input_registers, address: 5, type: uint16}
  state:        {table: input_registers, address: 6, type: uint16}
  error_code:   {table: input_registers, address: 7, type: uint16}
  speed:        {table: input_registers, address: 8, type: int16}
  charging:     {table: input_registers, address: 9, bit: 0}
  estop:        {table: input_registers, address: 9, bit: 1}
  arrived:      {table: input_registers, address: 9, bit: 2}
  drive_mode:   {table: input_registers, address: 9, type: uint16, mask: 0x0F00}
  voltage:      {table: input_registers, address: 10, type: float32, word_order: little}
  odometer:     {table: input_registers, address: 12, type: uint32, word_order: little}
  model_name:   {table: input_registers, address: 16, type: string, length: 16}
  estop_button: {table: discrete_inputs, address: 0}
  target_x:     {table: holding_registers, address: 100, type: int32}
  target_y:     {table: holding_registers, address: 102, type: int32}
  target_theta: {table: holding_registers, address: 104, type: int16}
  command:      {table: holding_registers, address: 105, type: uint16}
  go:           {table: coils, address: 0}

state:
  pose.x: {path: x, unit: mm}
  pose.y: {path: y, unit: mm}
  pose.theta: {path: heading, unit: centideg}
  velocity.linear: {path: speed, unit: mm/s}
  battery.percent: {path: battery, unit: permille}
  battery.charging: {path: charging}
  battery.voltage: {path: voltage}
  operational_state:
    path: state
    map: {0: idle, 1: moving, 2: paused, 3: charging, 4: error, 5: docking}
    default: unknown
  extra.error_code: {path: error_code}
  extra.drive_mode: {path: drive_mode, map: {0: off, 1: auto, 2: manual}, default: unknown}
  extra.model_name: {path: model_name}

telemetry:
  drive:
    odometer: {path: odometer, unit: mm}
    estop: {path: estop}
    target_x: {path: target_x, unit: mm}

commands:
  move_to:
    write:
      - {register: target_x, value: "${pose.x|mm|int}"}
      - {register: target_y, value: "${pose.y|mm|int}"}
      - {register: target_theta, value: "${pose.theta|centideg|int}"}
      - {register: go, value: true}
    readback: true
  pause:
    write: [{register: command, value: 1}]
    readback: true
  resume:
    write: [{register: command, value: 2}]
    readback: true
  cancel: [{register: command, value: 3}]
  dock: [{register: command, value: 4}]
