"""Data quality of a recording, after its single pass: counted, timed, never silently dropped.

- pressure: cycle-counter gaps and jumps per cylinder, time going backwards, blocks with
  an unexpected sample count;
- CAN: ids not in the DBC (counted per id), frames shorter than their DBC length,
  AliveCounter discontinuities per id (count and times), frames missing by time per id
  (gaps longer than 16 frames alias on a 4-bit counter, time does not), exact duplicates,
  time going backwards;
- the logger's clock: a backward step seen on every channel at once;
- automation: windows with a start and no end (or the reverse).

Results go to ``Recording.quality`` (numbers) and ``Recording.problems`` (sentences).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from . import can as can_decode
from . import contract
from .errors import DbcError
from .scan import Problem

CLOCK_STEP_MIN_S = 0.05  # a backward jump of log time larger than this on every channel is a clock step
MAX_TIMES_LISTED = 20


def _times(rec, ns: np.ndarray) -> list[float]:
    return [round(float(t), 6) for t in rec.t_s(ns[:MAX_TIMES_LISTED])]


def assess(rec) -> list[Problem]:
    problems: list[Problem] = []
    q: dict = {"pressure": {}, "can": {}, "clock_steps": [], "automation_unpaired": rec.unpaired_automation()}
    rec.quality = q
    backward_at: dict[str, np.ndarray] = {}

    # ---- pressure, per cylinder in file order
    for cyl, parts in sorted(rec._pressure_index.items()):
        cycle = np.concatenate([p[0] for p in parts])
        time = np.concatenate([p[1] for p in parts])
        sizes = np.concatenate([np.full(p[0].size, p[2]) for p in parts])
        d = np.diff(cycle)
        forward_gaps = d > 1
        jumps = d <= 0
        main = Counter(sizes.tolist()).most_common(1)[0][0] if sizes.size else 0
        odd = int(np.count_nonzero(sizes != main))
        back = np.flatnonzero(np.diff(time) < 0)
        q["pressure"][cyl] = {"blocks": int(cycle.size), "missing_cycles": int(d[forward_gaps].sum() - forward_gaps.sum()),
                              "counter_gaps": int(forward_gaps.sum()), "counter_jumps_back": int(jumps.sum()),
                              "unexpected_sample_count": odd, "samples_per_block": int(main),
                              "time_backwards": int(back.size)}
        channel = f"{contract.PRESSURE_TOPIC} cylinder {cyl}"
        if forward_gaps.any():
            problems.append(Problem("cycle-gap", f"{int(forward_gaps.sum())} gaps in the cycle counter, "
                                                 f"{q['pressure'][cyl]['missing_cycles']} cycles missing, at t = "
                                                 f"{_times(rec, time[1:][forward_gaps])} s", channel, count=int(forward_gaps.sum())))
        if jumps.any():
            problems.append(Problem("cycle-jump", f"the cycle counter steps back or repeats {int(jumps.sum())} times "
                                                  "(logger restart or wrap)", channel, count=int(jumps.sum())))
        if odd:
            problems.append(Problem("sample-count", f"{odd} blocks have a sample count other than {main}", channel, count=odd))
        if back.size:
            backward_at[channel] = time[back + 1]
            problems.append(Problem("time-backwards", f"log time goes backwards {back.size} times, at t = "
                                                      f"{_times(rec, time[back + 1])} s", channel, count=int(back.size)))

    # ---- CAN
    frames = rec.can
    if frames is not None and len(frames):
        try:
            db, source = rec.dbc()
        except DbcError as exc:
            problems.append(Problem("dbc", exc.what, contract.CAN_TOPIC))
            db, source = None, None
        q["can"]["dbc"] = source
        t = frames.log_time_ns
        back = np.flatnonzero(np.diff(t) < 0)
        if back.size:
            backward_at[contract.CAN_TOPIC] = t[back + 1]
            problems.append(Problem("time-backwards", f"log time goes backwards {back.size} times, at t = "
                                                      f"{_times(rec, t[back + 1])} s", contract.CAN_TOPIC, count=int(back.size)))
        if db is not None:
            _can_quality(rec, db, frames, q["can"], problems)

    # ---- the logger's clock: a backward step on every timed channel at about the same time
    if len(backward_at) >= 2:
        for t_step in next(iter(backward_at.values())):
            if all(np.any(np.abs(v - t_step) < 1e9) for v in backward_at.values()):
                q["clock_steps"].append(float(rec.t_s(t_step)))
        if q["clock_steps"]:
            problems.append(Problem("clock-step", f"the logger's clock stepped back at t = {q['clock_steps'][:5]} s "
                                                  "(every channel at once)", "-", count=len(q["clock_steps"])))
    if q["automation_unpaired"]:
        problems.append(Problem("window-unpaired", f"steady windows without both start and end: "
                                                   f"{q['automation_unpaired'][:10]}", contract.AUTOMATION_TOPIC,
                                count=len(q["automation_unpaired"])))
    return problems


def _can_quality(rec, db, frames, q: dict, problems: list[Problem]) -> None:
    known = {m.frame_id: m for m in db.messages}
    ids, counts = np.unique(frames.frame_id, return_counts=True)
    unknown = {int(i): int(n) for i, n in zip(ids, counts) if int(i) not in known}
    q["unknown_ids"] = {f"0x{i:X}": n for i, n in unknown.items()}
    if unknown:
        problems.append(Problem("unknown-id", f"{sum(unknown.values())} frames with ids not in the DBC: "
                                              f"{q['unknown_ids']} (ignored)", contract.CAN_TOPIC, count=sum(unknown.values())))
    q["missing_frames"], q["alive_counter_gaps"], q["malformed"], q["duplicates"] = {}, {}, {}, {}
    q["alive_counter_gap_times_s"] = {}
    for fid, message in known.items():
        sel = np.flatnonzero(frames.frame_id == fid)
        name = f"0x{fid:X}"
        if sel.size == 0:
            if fid not in contract.OPTIONAL_CAN_IDS:  # an optional id (0x304): this cell lacks the equipment
                q["missing_frames"][name] = None
            continue
        order = sel  # file order: the logger's; after a clock step sorting by time would interleave
        t = frames.log_time_ns[order]
        short = frames.length[order] < message.length
        if short.any():
            q["malformed"][name] = int(short.sum())
            problems.append(Problem("malformed", f"{int(short.sum())} frames of {message.name} ({name}) are shorter "
                                                 f"than its {message.length} bytes: skipped", contract.CAN_TOPIC,
                                    count=int(short.sum())))
        data = frames.data[order]
        dup = np.flatnonzero((np.diff(t) == 0) & np.all(data[1:] == data[:-1], axis=1))
        if dup.size:
            q["duplicates"][name] = int(dup.size)
            problems.append(Problem("duplicate", f"{dup.size} repeated frames of {message.name} ({name})",
                                    contract.CAN_TOPIC, count=int(dup.size)))
        period = contract.CAN_PERIOD_S.get(fid)
        dt = np.diff(t) * 1e-9
        if period is None:
            period = float(np.median(dt)) if dt.size else 0.0
        if period > 0 and dt.size:
            missing = np.clip(np.round(dt / period) - 1, 0, None)
            q["missing_frames"][name] = int(missing.sum())
            if missing.sum():
                problems.append(Problem("can-gap", f"{int(missing.sum())} frames of {message.name} ({name}) missing "
                                                   f"by time, in {int(np.count_nonzero(missing))} gaps at t = "
                                                   f"{_times(rec, t[1:][missing > 0])} s", contract.CAN_TOPIC,
                                        count=int(missing.sum())))
        counter = next((s for s in message.signals if s.name == "AliveCounter"), None)
        if counter is not None and (~short).sum() > 1:
            keep = ~short
            raw = can_decode.raw_values(data[keep], counter)
            step = np.diff(raw) % (1 << counter.length)
            breaks = np.flatnonzero(step != 1)
            q["alive_counter_gaps"][name] = int(breaks.size)
            q["alive_counter_gap_times_s"][name] = _times(rec, t[keep][1:][breaks])
            if breaks.size:
                problems.append(Problem("alive-counter", f"{breaks.size} AliveCounter discontinuities in {message.name} "
                                                         f"({name}) at t = {q['alive_counter_gap_times_s'][name]} s",
                                        contract.CAN_TOPIC, count=int(breaks.size)))
    q["can_gaps"] = int(sum(v for v in q["missing_frames"].values() if v))
