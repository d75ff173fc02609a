"""One emulated XM430-W350: its control table, the firmware's rules for reads and writes, and physics.

Physics is evaluated lazily: every access first advances the servo to the emulator's (virtual) time, so
no thread has to tick it. Motion in the position modes follows the firmware's profile, planned and sampled
by ``lightdome.sim.servos.motion`` (``plan_profile``, ``Profile``).

Not a servo's firmware in every detail: the trajectory restarts from rest at the present position on a new
goal; current and temperature are simple models (holding current + acceleration + external load; first
order heating towards ambient + k·I²).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lightdome.sim.servos import control_table as ct
from lightdome.sim.servos import packet as pk
from lightdome.sim.servos.motion import Profile, plan_profile

AMBIENT_C = 25.0
THERMAL_TAU_S = 120.0  # first-order time constant of the winding temperature
HEATING_C_PER_A2 = 45.0  # steady-state rise per ampere² of current
HOLD_CURRENT_UNITS = 6  # holding current with torque on (2.69 mA units)
STUCK_CURRENT_UNITS = 500  # a blocked motor pushing against its stop

FAULT_BITS = {
    "overload": ct.HW_OVERLOAD,
    "overheat": ct.HW_OVERHEATING,
    "overheating": ct.HW_OVERHEATING,
    "voltage": ct.HW_INPUT_VOLTAGE,
    "encoder": ct.HW_MOTOR_ENCODER,
    "shock": ct.HW_ELECTRICAL_SHOCK,
}

POSITION_MODES = (ct.MODE_POSITION, ct.MODE_EXTENDED_POSITION, ct.MODE_CURRENT_BASED_POSITION)


@dataclass
class FaultTrigger:
    bit: int
    at_time: float | None = None  # virtual seconds (absolute)
    at_position: int | None = None  # ticks


class WriteRejected(Exception):
    def __init__(self, error: int) -> None:
        super().__init__(pk.ERROR_NAMES.get(error, str(error)))
        self.error = error


class Servo:
    """An XM430-W350. All methods take the current virtual time ``now`` and are not thread-safe (the
    emulator holds its lock)."""

    def __init__(self, servo_id: int, baud_code: int = 3, position: int = 2048, now: float = 0.0,
                 instant: bool = False) -> None:
        self.table = ct.factory_defaults()
        ct.put(self.table, ct.ADDR_ID, servo_id)
        ct.put(self.table, ct.ADDR_BAUD_RATE, baud_code)
        self.instant = instant
        self.position = float(position)  # present position, ticks (float; reported rounded)
        self.velocity = 0.0  # ticks/ms
        self.profile: Profile | None = None
        self.temperature = AMBIENT_C
        self.last_t = now
        self.boot_t = now
        self.registered: tuple[int, bytes] | None = None
        self.triggers: list[FaultTrigger] = []
        self.stuck = False
        self.extra_load_units = 0.0  # external load, 2.69 mA units
        self.moves = 0  # number of moves started (for the state report)
        self.last_move: dict | None = None
        ct.put(self.table, ct.ADDR_GOAL_POSITION, position)
        self._refresh(now)

    # -- registers -------------------------------------------------------------------------------
    def reg(self, address: int) -> int:
        return ct.get(self.table, address)

    @property
    def id(self) -> int:
        return self.table[ct.ADDR_ID]

    @property
    def baud(self) -> int:
        return ct.BAUD_RATES.get(self.table[ct.ADDR_BAUD_RATE], 0)

    @property
    def return_delay_s(self) -> float:
        return self.table[ct.ADDR_RETURN_DELAY] * 2e-6

    @property
    def status_return_level(self) -> int:
        return self.table[ct.ADDR_STATUS_RETURN_LEVEL]

    @property
    def torque(self) -> bool:
        return self.table[ct.ADDR_TORQUE_ENABLE] == 1

    @property
    def hardware_error(self) -> int:
        return self.table[ct.ADDR_HARDWARE_ERROR_STATUS]

    @property
    def alert(self) -> int:
        """Alert bit for the status packet's error byte."""
        return pk.ALERT_BIT if self.hardware_error else 0

    # -- physics ---------------------------------------------------------------------------------
    def update(self, now: float) -> None:
        """Advance to virtual time ``now``, firing any fault trigger on the way."""
        if now < self.last_t:
            now = self.last_t
        while True:
            t_fire, trig = self._next_trigger(now)
            if trig is None:
                break
            self._advance(t_fire)
            self.triggers.remove(trig)
            self.latch(trig.bit, t_fire)
        self._advance(now)
        self._refresh(now)

    def _next_trigger(self, now: float) -> tuple[float, FaultTrigger | None]:
        best: tuple[float, FaultTrigger | None] = (math.inf, None)
        for trig in self.triggers:
            t = None
            if trig.at_time is not None and trig.at_position is None:
                t = max(trig.at_time, self.last_t)
            elif trig.at_position is not None:
                if abs(self.position - trig.at_position) < 0.5:
                    t = self.last_t
                elif self.profile is not None and not self.stuck and self.torque:
                    tp = self.profile.time_at_position(trig.at_position)
                    if tp is not None and tp >= self.last_t:
                        t = tp
                if t is not None and trig.at_time is not None:
                    t = max(t, trig.at_time)
            elif trig.at_time is None:
                t = self.last_t
            if t is not None and t <= now and t < best[0]:
                best = (t, trig)
        return best

    def _advance(self, t: float) -> None:
        dt = max(0.0, t - self.last_t)
        if self.profile is not None and self.torque and not self.stuck:
            self.position, self.velocity = self.profile.at(t)
            if (t - self.profile.t0) * 1000.0 >= self.profile.duration_ms:
                self.profile = None
                self.velocity = 0.0
        elif self.torque and not self.stuck and self.reg(ct.ADDR_OPERATING_MODE) == ct.MODE_VELOCITY:
            v = self.reg(ct.ADDR_GOAL_VELOCITY) * ct.VELOCITY_UNIT_RPM * ct.TICKS_PER_REV / 60000.0
            self.position += v * dt * 1000.0
            self.velocity = v
        else:
            self.velocity = 0.0
        # First-order heating towards ambient + k·I² (current taken at the end of the step).
        amps = abs(self._current_units(t)) * ct.CURRENT_UNIT_MA / 1000.0
        target = AMBIENT_C + HEATING_C_PER_A2 * amps * amps
        self.temperature = target + (self.temperature - target) * math.exp(-dt / THERMAL_TAU_S)
        self.last_t = t
        if self.temperature > self.table[ct.ADDR_TEMPERATURE_LIMIT] and not self.hardware_error & ct.HW_OVERHEATING:
            self.latch(ct.HW_OVERHEATING, t)

    def _current_units(self, t: float) -> float:
        if not self.torque:
            return 0.0
        units = HOLD_CURRENT_UNITS + self.extra_load_units
        if self.stuck and self.profile is not None:
            units += STUCK_CURRENT_UNITS
        elif self.profile is not None:
            # Inertia: about 1 unit per (tick/ms²)·1e4, plus a little viscous friction.
            units += self.profile.acceleration(t) * 4e4 + abs(self.velocity) * 20.0
        return min(units, self.reg(ct.ADDR_CURRENT_LIMIT))

    def _refresh(self, now: float) -> None:
        """Write the physical state into the read-only RAM registers."""
        tbl = self.table
        pos = int(round(self.position))
        goal = self.reg(ct.ADDR_GOAL_POSITION)
        ct.put(tbl, ct.ADDR_PRESENT_POSITION, pos)
        rpm = self.velocity * 60000.0 / ct.TICKS_PER_REV
        ct.put(tbl, ct.ADDR_PRESENT_VELOCITY, int(round(rpm / ct.VELOCITY_UNIT_RPM)))
        current = int(round(self._current_units(now)))
        ct.put(tbl, ct.ADDR_PRESENT_CURRENT, current if self.velocity >= 0 else -current)
        ct.put(tbl, ct.ADDR_PRESENT_PWM, min(885, current // 2) if self.torque else 0)
        ct.put(tbl, ct.ADDR_PRESENT_TEMPERATURE, int(round(self.temperature)))
        ct.put(tbl, ct.ADDR_REALTIME_TICK, int((now - self.boot_t) * 1000.0) % 32768)
        ct.put(tbl, ct.ADDR_PRESENT_INPUT_VOLTAGE, 120)
        if self.profile is not None:
            traj_pos, traj_vel = self.profile.at(now)
        else:
            traj_pos, traj_vel = (goal if self.torque else pos), 0.0
        ct.put(tbl, ct.ADDR_POSITION_TRAJECTORY, int(round(traj_pos)))
        ct.put(tbl, ct.ADDR_VELOCITY_TRAJECTORY,
               int(round(traj_vel * 60000.0 / ct.TICKS_PER_REV / ct.VELOCITY_UNIT_RPM)))
        threshold = self.reg(ct.ADDR_MOVING_THRESHOLD)
        position_mode = self.reg(ct.ADDR_OPERATING_MODE) in POSITION_MODES
        ongoing = self.profile is not None and self.torque
        if position_mode:
            in_position = abs(goal - pos) <= threshold
            moving = ongoing or (self.torque and not in_position)
        else:
            in_position = False
            moving = abs(self.reg(ct.ADDR_PRESENT_VELOCITY)) > threshold
        tbl[ct.ADDR_MOVING] = 1 if moving else 0
        status = 0
        if in_position and self.torque:
            status |= 0x01
        if ongoing:
            status |= 0x02
        if self.stuck and ongoing:
            status |= 0x08  # following error
        kind = self.profile.kind if self.profile is not None else (self.last_move or {}).get("kind", 0)
        status |= (kind & 0x3) << 4
        tbl[ct.ADDR_MOVING_STATUS] = status

    def latch(self, bit: int, now: float) -> None:
        """Latch a hardware error; a bit enabled in Shutdown turns torque off (only REBOOT clears it)."""
        self.table[ct.ADDR_HARDWARE_ERROR_STATUS] |= bit
        if bit & self.table[ct.ADDR_SHUTDOWN]:
            self._torque_off()
        if bit == ct.HW_OVERHEATING:
            self.temperature = max(self.temperature, self.table[ct.ADDR_TEMPERATURE_LIMIT] + 1.0)

    def _torque_off(self) -> None:
        self.table[ct.ADDR_TORQUE_ENABLE] = 0
        self.profile = None
        self.velocity = 0.0

    def _start_move(self, now: float) -> None:
        goal = self.reg(ct.ADDR_GOAL_POSITION)
        prof = plan_profile(now, self.position, goal, self.reg(ct.ADDR_PROFILE_VELOCITY),
                            self.reg(ct.ADDR_PROFILE_ACCELERATION), self.table[ct.ADDR_DRIVE_MODE],
                            self.reg(ct.ADDR_VELOCITY_LIMIT))
        self.moves += 1
        self.last_move = {"start": self.position, "goal": goal, "start_time": now,
                          "duration_s": prof.duration_ms / 1000.0, "accel_s": prof.accel_ms / 1000.0,
                          "kind": prof.kind,
                          "profile_velocity": self.reg(ct.ADDR_PROFILE_VELOCITY),
                          "profile_acceleration": self.reg(ct.ADDR_PROFILE_ACCELERATION)}
        if self.instant or prof.duration_ms <= 0:
            self.profile = None
            if not self.stuck:
                self.position = float(goal)
            self.last_move["duration_s"] = 0.0
        else:
            self.profile = prof

    # -- firmware: read / write --------------------------------------------------------------------
    def read(self, address: int, length: int, now: float) -> tuple[int, bytes]:
        """(error number, data) of a READ."""
        if length == 0:
            return pk.ERR_DATA_LENGTH, b""
        if address + length > ct.TABLE_SIZE:
            return pk.ERR_ACCESS, b""
        self.update(now)
        data = bytearray(self.table[address:address + length])
        for i in range(length):
            target = ct.INDIRECT_DATA.get(address + i)
            if target is not None:
                indirect = ct.get(self.table, target)
                data[i] = self.table[indirect] if 0 <= indirect < ct.TABLE_SIZE else 0
        return pk.ERR_NONE, bytes(data)

    def check_write(self, address: int, data: bytes) -> list[tuple[ct.Field, int]]:
        """Validate a WRITE as the firmware does; return the (field, value) pairs or raise WriteRejected."""
        n = len(data)
        if n == 0:
            raise WriteRejected(pk.ERR_DATA_LENGTH)
        if address + n > ct.TABLE_SIZE:
            raise WriteRejected(pk.ERR_ACCESS)
        # Resolve Indirect Data bytes to the addresses their Indirect Address points at, then group the
        # bytes by field: every field written must be covered completely.
        parts: dict[ct.Field, dict[int, int]] = {}
        for i, byte in enumerate(data):
            a = address + i
            pointer = ct.INDIRECT_DATA.get(a)
            if pointer is not None:
                a = ct.get(self.table, pointer)
            f = ct.OWNER[a] if 0 <= a < ct.TABLE_SIZE else None
            if f is None or not f.writable:
                raise WriteRejected(pk.ERR_ACCESS)
            parts.setdefault(f, {})[a - f.address] = byte
        if any(len(got) != f.size for f, got in parts.items()):
            raise WriteRejected(pk.ERR_DATA_LENGTH)
        if self.torque and any(f.eeprom for f in parts):
            raise WriteRejected(pk.ERR_ACCESS)
        values = []
        for f, got in parts.items():
            value = int.from_bytes(bytes(got[i] for i in range(f.size)), "little", signed=f.signed)
            if f.min is not None and not f.min <= value <= f.max:
                raise WriteRejected(pk.ERR_DATA_RANGE)
            if f.address == ct.ADDR_OPERATING_MODE and value not in ct.OPERATING_MODES:
                raise WriteRejected(pk.ERR_DATA_RANGE)
            values.append((f, value))
        for f, value in values:
            self._check_limit(f, value, values)
        return values

    def _check_limit(self, f: ct.Field, value: int, values: list[tuple[ct.Field, int]]) -> None:
        def limit(address: int) -> int:
            for g, v in values:  # a limit written in the same packet counts
                if g.address == address:
                    return v
            return self.reg(address)

        if f.address == ct.ADDR_GOAL_POSITION and self.reg(ct.ADDR_OPERATING_MODE) == ct.MODE_POSITION:
            if not limit(ct.ADDR_MIN_POSITION_LIMIT) <= value <= limit(ct.ADDR_MAX_POSITION_LIMIT):
                raise WriteRejected(pk.ERR_DATA_LIMIT)
        elif f.address == ct.ADDR_GOAL_VELOCITY and abs(value) > limit(ct.ADDR_VELOCITY_LIMIT):
            raise WriteRejected(pk.ERR_DATA_LIMIT)
        elif f.address == ct.ADDR_GOAL_CURRENT and abs(value) > limit(ct.ADDR_CURRENT_LIMIT):
            raise WriteRejected(pk.ERR_DATA_LIMIT)
        elif f.address == ct.ADDR_GOAL_PWM and abs(value) > limit(ct.ADDR_PWM_LIMIT):
            raise WriteRejected(pk.ERR_DATA_LIMIT)

    def write(self, address: int, data: bytes, now: float) -> int:
        """Validate and apply a WRITE; returns the error number (0 on success)."""
        self.update(now)
        try:
            values = self.check_write(address, data)
        except WriteRejected as exc:
            return exc.error
        self._apply(values, now)
        return pk.ERR_NONE

    def _apply(self, values: list[tuple[ct.Field, int]], now: float) -> None:
        was_torque = self.torque
        goal_written = False
        for f, value in values:
            if f.address == ct.ADDR_HOMING_OFFSET:  # Present Position includes the offset
                self.position += value - self.reg(ct.ADDR_HOMING_OFFSET)
            if f.address == ct.ADDR_TORQUE_ENABLE and value == 1 and \
                    self.hardware_error & self.table[ct.ADDR_SHUTDOWN]:
                continue  # torque stays off while a shutdown error is latched
            ct.put(self.table, f.address, value)
            if f.address == ct.ADDR_GOAL_POSITION:
                goal_written = True
        position_mode = self.reg(ct.ADDR_OPERATING_MODE) in POSITION_MODES
        if was_torque and not self.torque:
            self._torque_off()
        elif self.torque and position_mode and (goal_written or not was_torque):
            self._start_move(now)
        self._refresh(now)

    def reg_write(self, address: int, data: bytes, now: float) -> int:
        self.update(now)
        try:
            self.check_write(address, data)
        except WriteRejected as exc:
            return exc.error
        self.registered = (address, bytes(data))
        self.table[ct.ADDR_REGISTERED_INSTRUCTION] = 1
        return pk.ERR_NONE

    def action(self, now: float) -> int:
        if self.registered is None:
            return pk.ERR_INSTRUCTION
        address, data = self.registered
        self.registered = None
        self.table[ct.ADDR_REGISTERED_INSTRUCTION] = 0
        return self.write(address, data, now)

    def reboot(self, now: float) -> None:
        """Restart the firmware: RAM back to defaults, hardware error cleared, EEPROM kept."""
        self.update(now)
        eeprom = bytes(self.table[:ct.EEPROM_END])
        self.table = ct.factory_defaults()
        self.table[:ct.EEPROM_END] = eeprom
        self.profile = None
        self.velocity = 0.0
        self.registered = None
        self.triggers = [t for t in self.triggers if t.at_time is not None or t.at_position is not None]
        self.boot_t = now
        self.temperature = min(self.temperature, self.table[ct.ADDR_TEMPERATURE_LIMIT] - 5.0)
        ct.put(self.table, ct.ADDR_GOAL_POSITION, int(round(self.position)))
        self._refresh(now)

    def factory_reset(self, option: int, now: float) -> int:
        """FACTORY_RESET: 0xFF everything, 0x01 all but ID, 0x02 all but ID and baud rate."""
        if option not in (0x01, 0x02, 0xFF):
            return pk.ERR_DATA_RANGE
        self.update(now)
        keep_id, keep_baud = self.id, self.table[ct.ADDR_BAUD_RATE]
        self.position -= self.reg(ct.ADDR_HOMING_OFFSET)  # back to the raw encoder position
        self.table = ct.factory_defaults()
        if option in (0x01, 0x02):
            self.table[ct.ADDR_ID] = keep_id
        if option == 0x02:
            self.table[ct.ADDR_BAUD_RATE] = keep_baud
        self.profile = None
        self.registered = None
        ct.put(self.table, ct.ADDR_GOAL_POSITION, int(round(self.position)))
        self._refresh(now)
        return pk.ERR_NONE

    def clear_multi_turn(self, now: float) -> int:
        self.update(now)
        if self.profile is not None:
            return pk.ERR_RESULT_FAIL
        self.position = float(int(round(self.position)) % ct.TICKS_PER_REV)
        ct.put(self.table, ct.ADDR_GOAL_POSITION, int(self.position))
        self._refresh(now)
        return pk.ERR_NONE

    # -- state for the control channel ----------------------------------------------------------
    def state(self, now: float) -> dict:
        self.update(now)
        hw = self.hardware_error
        return {
            "id": self.id,
            "present_position": self.reg(ct.ADDR_PRESENT_POSITION),
            "goal_position": self.reg(ct.ADDR_GOAL_POSITION),
            "moving": self.table[ct.ADDR_MOVING],
            "moving_status": self.table[ct.ADDR_MOVING_STATUS],
            "torque_enable": self.table[ct.ADDR_TORQUE_ENABLE],
            "hardware_error": hw,
            "hardware_error_names": [name for bit, name in ct.HARDWARE_ERROR_NAMES.items() if hw & bit],
            "present_velocity": self.reg(ct.ADDR_PRESENT_VELOCITY),
            "present_current": self.reg(ct.ADDR_PRESENT_CURRENT),
            "temperature": self.table[ct.ADDR_PRESENT_TEMPERATURE],
            "temperature_exact": round(self.temperature, 3),
            "operating_mode": self.table[ct.ADDR_OPERATING_MODE],
            "baud_rate": self.baud,
            "profile_velocity": self.reg(ct.ADDR_PROFILE_VELOCITY),
            "profile_acceleration": self.reg(ct.ADDR_PROFILE_ACCELERATION),
            "stuck": self.stuck,
            "extra_load": self.extra_load_units,
            "pending_faults": [{"bit": t.bit, "at_time": t.at_time, "at_position": t.at_position}
                               for t in self.triggers],
            "moves": self.moves,
            "last_move": dict(self.last_move) if self.last_move else None,
        }
