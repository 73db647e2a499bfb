"""The PIL modes' bookkeeping on the node (thesis sections 4.2.3, 4.3.3): the steps of pil-lockstep (counted, lost,
repeated; their virtual time), and the state frames that answer each cycle on PIL readings (PIL_Attitude,
PIL_State, PIL_Filter, PIL_Bias): the angles in float32, the step echoed, the filter's flags and task time."""
from __future__ import annotations

from collections.abc import Callable

import can

from vimu.firmware_sim.filters.base import Attitude
from vimu.firmware_sim.filters.ekf import Ekf
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.sensors.pil import (FALLBACK, NORMAL, SATURATED, STALE, STEP_LOST, VALID, PilCounters,
                                           PilInputs, StepFrame)
from vimu.firmware_sim.units import RAD


def corrections(ekf: Ekf | None) -> tuple[int, int, int, int]:
    """The EKF's accepted and rejected GPS and magnetometer updates so far (zeros for the CF)."""
    if ekf is None:
        return 0, 0, 0, 0
    acc, rej = ekf.accepted, ekf.rejected
    return acc.get("gps", 0), rej.get("gps", 0), acc.get("mag", 0), rej.get("mag", 0)


class PilSteps:
    """The step being run and the steps so far; the corrections the last step made; the outputs last sent (a
    repeated step gets them again)."""

    def __init__(self) -> None:
        self.reset()
        self.last_outputs: list[can.Message] = []

    def reset(self) -> None:
        """A new mode: the step count and time start again."""
        self.step: StepFrame | None = None
        self.last_counter: int | None = None
        self.time_ns = 0
        self.step_lost = False
        #: the EKF's GPS and magnetometer updates accepted and rejected in the last step (1 or 0 each)
        self.corrections = [0, 0, 0, 0]

    def start(self, mode: int, pil: PilInputs) -> None:
        """A new mode: the PIL inputs and the steps afresh. Entering a PIL mode starts a session: its counters
        (PIL_Status) start at 0; normal mode keeps them."""
        pil.reset()
        if mode != NORMAL:
            pil.counters = PilCounters()
        self.reset()

    def take(self, msg: can.Message, pil: PilInputs, send: Callable[[can.Message], None]) -> StepFrame | None:
        """pil-lockstep: the step a PIL_Step frame asks to run; None when it is not one, or repeats the last (its
        outputs are sent again)."""
        step = pil.step(msg)
        if step is None:
            return None
        if not self.advance(step, pil):
            for out in self.last_outputs:
                send(out)
            return None
        return step

    def advance(self, step: StepFrame, pil: PilInputs) -> bool:
        """pil-lockstep: take ``step`` (True: run its cycle). A step that repeats the last is not run again; a jump
        in the counter counts the steps lost."""
        last, c = self.last_counter, pil.counters
        if last is not None and step.counter == last:
            c.repeated += 1
            return False
        self.step_lost = last is not None and step.counter != (last + 1) & 0xFFFF
        if last is not None and self.step_lost:
            c.lost += (step.counter - last - 1) & 0xFFFF
        self.last_counter = step.counter
        c.steps += 1
        self.step = step
        self.time_ns += step.dt_ns
        return True

    def note_corrections(self, before: tuple[int, ...], after: tuple[int, ...]) -> None:
        self.corrections = [int(x > y) for x, y in zip(after, before)]

    def flags(self, a: Attitude, pil: PilInputs, saturated: bool) -> int:
        """The flags of this cycle's PIL state as ``sensors.pil.FLAG_BITS`` (``saturated``: the readings the cycle
        ran on were)."""
        f = pil.last_flags
        return ((VALID if a.valid else 0) | (FALLBACK if a.fallback else 0) | (STALE if f.get("stale") else 0)
                | (SATURATED if saturated else 0) | (STEP_LOST if self.step_lost else 0))

    def outputs(self, f: Frames, a: Attitude, counter: int, pil: PilInputs, saturated: bool, ekf: Ekf | None,
                filter_ns: int) -> list[can.Message]:
        """The state frames of this cycle (``counter``: the step it echoes; ``filter_ns``: the filter task's time)."""
        gps_acc, gps_rej, mag_acc, mag_rej = self.corrections
        flags = pil.last_flags
        var = ekf.roll_variance_deg2() if ekf is not None and ekf.initialised else 0.0
        outs = [
            f.encode("PIL_Attitude", {"PilRoll": a.roll, "PilPitch": a.pitch}),
            f.encode("PIL_State", {
                "PilYaw": a.yaw, "PilStepEcho": counter, "PilValid": int(a.valid), "PilFallback": int(a.fallback),
                "PilGpsAccepted": gps_acc, "PilGpsRejected": gps_rej, "PilMagAccepted": mag_acc,
                "PilMagRejected": mag_rej, "PilInputStale": flags.get("stale", 0),
                "PilInputSaturated": int(saturated), "PilInputsFresh": flags.get("fresh", 0),
                "PilStepLost": int(self.step_lost)}),
            f.encode("PIL_Filter", {"PilFilterTime": filter_ns * 1e-6, "PilRollVar": min(float(var), 3.4e38),
                                    "PilFilterStep": counter}),
        ]
        if ekf is not None and ekf.n_bg and ekf.initialised:
            bx, by, bz = (float(v) * RAD for v in ekf.x[6:9])
            outs.append(f.encode("PIL_Bias", {"PilBiasGx": bx, "PilBiasGy": by, "PilBiasGz": bz,
                                              "PilBiasStep": counter}))
        self.last_outputs = outs
        return outs
