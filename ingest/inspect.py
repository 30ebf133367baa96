"""What a recording holds: the summary behind ``resotherm inspect``."""

from __future__ import annotations

from datetime import datetime, timezone

from .contract import probe_sheet
from .recording import Recording


def iso_time(ns: int | None) -> str | None:
    """A log time in nanoseconds since 1970 as ISO 8601 UTC to the microsecond (None stays None)."""
    if ns is None:
        return None
    t = datetime.fromtimestamp(ns // 1_000_000_000, tz=timezone.utc).replace(microsecond=(ns % 1_000_000_000) // 1000)
    return t.isoformat(timespec="microseconds").replace("+00:00", "Z")


def _plain(v) -> str:
    """A metadata or quality value as text: lists joined, mappings as "key value", nothing as "-"."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_plain(x)}" for k, x in v.items()) or "-"
    if isinstance(v, (list, tuple, set)):
        return ", ".join(_plain(x) for x in v) or "-"
    return str(v)


def inspect_recording(path, dbc=None) -> dict:
    """Read the whole file once and describe it: channels, counts, time span, metadata,
    attachments and every problem found. Raises :class:`resotherm.ingest.errors.IngestError` when
    the file cannot be read at all (not MCAP, no pressure channel, pressure schema not the
    contract's)."""
    rec = Recording(path, dbc=dbc)
    per_cylinder: dict[int, int] = {}
    layouts: set[tuple] = set()
    speeds = []
    for batch in rec.stream():
        per_cylinder[batch.cylinder] = per_cylinder.get(batch.cylinder, 0) + len(batch)
        layouts.add((batch.n_samples, batch.start_angle_deg, batch.resolution_deg))
        speeds.append(batch.speed_rpm)
    import numpy as np

    speed = np.concatenate(speeds) if speeds else np.zeros(0)
    channels = []
    for ch in sorted(rec.scan.channels.values(), key=lambda c: c.id):
        schema = rec.scan.schemas.get(ch.schema_id)
        channels.append({"topic": ch.topic, "message_encoding": ch.message_encoding,
                         "schema": schema.name if schema else None, "schema_encoding": schema.encoding if schema else None,
                         "messages": rec.message_counts.get(ch.topic, 0)})
    span = None
    if rec.first_log_time_ns is not None:
        span = {"first_log_time_ns": rec.first_log_time_ns, "last_log_time_ns": rec.last_log_time_ns,
                "first_log_time": iso_time(rec.first_log_time_ns), "last_log_time": iso_time(rec.last_log_time_ns),
                "duration_s": (rec.last_log_time_ns - rec.first_log_time_ns) * 1e-9}
    return {
        "file": str(path),
        "bytes_read": rec.scan.bytes_read,
        "complete": rec.scan.footer and not rec.scan.truncated,
        "chunks": rec.scan.chunks, "chunks_skipped": rec.scan.chunks_skipped,
        "compression": sorted(rec.scan.compressions),
        "channels": channels,
        "time_span": span,
        "metadata": rec.metadata,
        "probe_sheet": probe_sheet_summary(rec.metadata),
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)} for a in rec.attachments],
        "pressure": {"blocks_per_cylinder": {str(c): n for c, n in sorted(per_cylinder.items())},
                     "layouts": [{"n_samples": n, "start_angle_deg": s, "resolution_deg": r} for n, s, r in sorted(layouts)],
                     "speed_rpm": {"min": float(speed.min()), "max": float(speed.max())} if speed.size else None},
        "can": {"frames": len(rec.can) if rec.can is not None else 0, **rec.quality.get("can", {})},
        "automation": {"windows": rec.automation_windows().height},
        "quality": {k: v for k, v in rec.quality.items() if k != "can"},
        "problems": [p.as_dict() for p in rec.problems],
    }


def probe_sheet_summary(metadata: dict) -> dict:
    """The probe sheet (contract 1.2) as read: its parsed keys and what was ignored, or that there is none."""
    sheet, problems = probe_sheet(metadata)
    return {"present": sheet is not None, "parsed": sheet, "ignored": problems}


def format_report(info: dict) -> str:
    """The human-readable form of :func:`inspect_recording`."""
    lines = [f"{info['file']}: {'complete' if info['complete'] else 'INCOMPLETE'}, {info['bytes_read']} bytes read, "
             f"{info['chunks']} chunks ({', '.join(info['compression']) or 'none'})"]
    span = info["time_span"]
    if span:
        lines.append(f"time span: {span['duration_s']:.3f} s, log time {iso_time(span['first_log_time_ns'])} "
                     f"to {iso_time(span['last_log_time_ns'])}")
    lines.append("channels:")
    for ch in info["channels"]:
        lines.append(f"  {ch['topic']:<22} {ch['messages']:>9} messages  {ch['schema']} ({ch['message_encoding']})")
    for name, values in info["metadata"].items():
        lines.append(f"metadata {name}: " + (", ".join(f"{k}={_plain(v)}" for k, v in values.items())
                                              if isinstance(values, dict) else _plain(values)))
    probes = info.get("probe_sheet") or {}
    if not probes.get("present"):
        lines.append("probe sheet: none (contract 1.2 metadata probes absent): the probe installation is unknown, "
                     "a run assumes it (wider band)")
    else:
        lines.append("probe sheet: " + (", ".join(f"{k}={_plain(v)}" for k, v in probes["parsed"].items()) or "no usable key"))
        lines += [f"  ignored: {msg}" for msg in probes["ignored"]]
    for att in info["attachments"]:
        lines.append(f"attachment {att['name']} ({att['media_type']}, {att['bytes']} bytes)")
    p = info["pressure"]
    blocks = ", ".join(f"{c}: {n}" for c, n in p["blocks_per_cylinder"].items()) or "none"
    layouts = "; ".join(f"{lay['n_samples']} samples from {lay['start_angle_deg']:g} deg every {lay['resolution_deg']:g} deg"
                        for lay in p["layouts"]) or "none"
    lines.append(f"pressure: blocks per cylinder {blocks}; layout {layouts}"
                 + (f", speed {p['speed_rpm']['min']:.0f}-{p['speed_rpm']['max']:.0f} rpm" if p["speed_rpm"] else ""))
    c = info["can"]
    lines.append(f"CAN: {c['frames']} frames" + (f", DBC from the {c['dbc']}" if c.get("dbc") else "")
                 + (f", {c.get('can_gaps', 0)} frames missing by time" if "can_gaps" in c else ""))
    lines.append(f"automation: {info['automation']['windows']} steady windows")
    if info["problems"]:
        lines.append(f"problems ({len(info['problems'])}):")
        for pr in info["problems"]:
            where = f"{pr['channel']}: " if pr.get("channel") else ""
            lines.append(f"  [{pr['kind']}] {where}{pr['detail']}")
    else:
        lines.append("problems: none")
    return "\n".join(lines)
