"""Dynamixel Protocol 2.0 servo emulator (XM430-W350 on a pseudo-terminal). See docs/servo-emulator.md.

Modules: ``packet`` (codec), ``control_table`` (XM430-W350 table), ``servo`` (one servo: firmware rules
and physics), ``motion`` (its move profiles), ``bus`` (``ServoBus``: the bus logic, ``handle(packet)``,
without I/O), ``instructions`` (what each instruction does), ``emulator`` (``ServoEmulator``: the bus on a
pty), ``control`` (JSON-lines control socket and ``EmulatorClient``), ``testing`` (``spawn_emulator``,
``RawPort``), ``cli`` (``lightdome sim servos``).
"""
