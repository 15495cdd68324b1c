"""``impctl info``: what a recording holds: keys, counts, rates, gaps, duration and metadata.

Counts and times come from the file's summary (no message is read); sequence gaps from the recorder's
summary record. With ``scan`` (or when the file has no recorder summary, as a recovered file), every
message header is read and the gaps, seq ranges and per-key rates are computed from the data itself.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from services.playback.source import Recording, open_recording
from services.recorder.stats import KeyStats, SessionStats, read_header

DEFAULT_STREAM_KEYS = ("robot/state", "robot/command", "controller/status", "sim/truth", "clock/ack", "ft/wrench")


def _stats_key(channel) -> str:
    return channel.relative_key if channel.via == "put" else f"{channel.relative_key}?{channel.via}"


def scan_stats(recording: Recording, stream_keys=DEFAULT_STREAM_KEYS) -> tuple[dict[str, Any], dict[str, tuple[int, int]]]:
    """Per-key statistics from every header, and each key's first and last log time."""
    stats = SessionStats(list(stream_keys))
    times: dict[str, list[int]] = {}
    for channel, message in recording.messages():
        if channel.derived:
            continue
        key = _stats_key(channel)
        canonical = channel.canonical_key or channel.relative_key
        header = read_header(message.data)
        if key not in stats.keys:
            stats.keys[key] = KeyStats(stream=canonical in stats.stream_keys and channel.via == "put")
        stats.keys[key].add(header)
        span = times.setdefault(key, [message.log_time, message.log_time])
        span[1] = message.log_time
    return stats.as_dict(), {k: (v[0], v[1]) for k, v in times.items()}


def recording_info(path: str | Path, *, scan: bool = False) -> dict[str, Any]:
    with open_recording(path) as recording:
        return _info(recording, scan)


def _info(recording: Recording, scan: bool) -> dict[str, Any]:
    session = recording.session
    summary = recording.recorder_summary
    by_key: dict[str, dict[str, Any]] = defaultdict(lambda: {"messages": 0, "channels": []})
    derived = []
    for cid, channel in sorted(recording.channels.items()):
        count = recording.channel_counts.get(cid, 0)
        if channel.derived:
            derived.append({"topic": channel.topic, "schema": channel.schema_name, "messages": count})
            continue
        entry = by_key[_stats_key(channel)]
        entry["messages"] += count
        entry["key"] = channel.relative_key
        entry["topic"] = channel.topic
        entry["via"] = channel.via
        entry["type"] = channel.schema_name or "(no schema)"
        entry["channels"].append(cid)
    recorded_stats: dict[str, Any] = {}
    source = "none"
    times: dict[str, tuple[int, int]] = {}
    if scan or not summary.get("keys"):
        recorded_stats, times = scan_stats(recording)
        source = "scan"
    else:
        try:
            recorded_stats = json.loads(summary["keys"])
            source = "recorder summary"
        except ValueError:
            recorded_stats, times = scan_stats(recording)
            source = "scan"
    duration = recording.duration_s
    keys_out = []
    for name in sorted(by_key):
        entry = by_key[name]
        stats = recorded_stats.get(name, {})
        span = times.get(name)
        key_duration = (span[1] - span[0]) * 1e-9 if span else duration
        rate = (entry["messages"] - 1) / key_duration if span and key_duration > 0 and entry["messages"] > 1 else (
            entry["messages"] / duration if duration > 0 else None)
        keys_out.append({
            "key": entry["key"], "topic": entry["topic"], "via": entry["via"], "type": entry["type"],
            "messages": entry["messages"], "rate_hz": rate,
            "first_seq": stats.get("first_seq"), "last_seq": stats.get("last_seq"),
            "stream": stats.get("stream", False), "gaps": stats.get("gaps"), "missing": stats.get("missing"),
            "repeats": stats.get("repeats"), "out_of_order": stats.get("out_of_order"),
            "undecodable": stats.get("undecodable"),
        })
    metadata = {name: _shorten(values) for name, values in recording.metadata.items()}
    return {
        "file": str(recording.path),
        "size_bytes": recording.size,
        "library": recording.library,
        "complete": True,
        "chunks": recording.chunk_count,
        "compression": recording.compression,
        "messages": recording.message_count,
        "start_unix_ns": recording.start_ns,
        "end_unix_ns": recording.end_ns,
        "duration_s": duration,
        "session_id": session.get("session_id"),
        "part": session.get("part"),
        "prefix": recording.prefix,
        "mode": session.get("mode"),
        "revision": session.get("revision"),
        "gaps_from": source,
        "gaps": sum(k["gaps"] or 0 for k in keys_out),
        "missing": sum(k["missing"] or 0 for k in keys_out),
        "keys": keys_out,
        "derived": derived,
        "metadata": metadata,
    }


def _shorten(values: dict[str, str]) -> dict[str, Any]:
    """Metadata for display: JSON values decoded, so ``--json`` prints them as structures."""
    out: dict[str, Any] = {}
    for name, text in values.items():
        if text[:1] in "{[":
            try:
                out[name] = json.loads(text)
                continue
            except ValueError:
                pass
        out[name] = text
    return out


def format_info(info: dict[str, Any]) -> str:
    import time

    start = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(info["start_unix_ns"] / 1e9)) if info["start_unix_ns"] else "-"
    lines = [
        f"file      {info['file']}  ({info['size_bytes'] / 1e6:.2f} MB, {info['chunks']} chunks, "
        f"{'/'.join(info['compression']) or 'no chunks'})",
        f"session   {info['session_id'] or '-'} part {info['part'] or '-'}  prefix {info['prefix'] or '-'}  "
        f"mode {info['mode'] or '-'}  revision {info['revision'] or '-'}",
        f"time      {start}  duration {info['duration_s']:.3f} s  ({info['messages']} messages)",
        f"gaps      {info['gaps']} gap(s), {info['missing']} step(s) missing (from the {info['gaps_from']})",
        "",
        f"{'key':<28}{'type':<20}{'via':<7}{'messages':>9}{'rate Hz':>10}  {'seq':<15}{'gaps':>6}{'missing':>9}{'repeats':>9}",
    ]
    for k in info["keys"]:
        seq = "-" if k["first_seq"] is None else f"{k['first_seq']}..{k['last_seq']}"
        rate = "-" if k["rate_hz"] is None else f"{k['rate_hz']:.1f}"

        def num(v):
            return "-" if v is None else str(v)

        lines.append(f"{k['key']:<28}{k['type']:<20}{k['via']:<7}{k['messages']:>9}{rate:>10}  {seq:<15}"
                     f"{num(k['gaps']):>6}{num(k['missing']):>9}{num(k['repeats']):>9}")
    for d in info["derived"]:
        lines.append(f"{d['topic']:<48}{d['schema']:<24}{d['messages']:>9}  (derived, for Foxglove)")
    lines.append("")
    for name, values in info["metadata"].items():
        shown = ", ".join(f"{k}={_brief(v)}" for k, v in values.items() if k not in ("config", "keys"))
        lines.append(f"metadata  {name}: {shown}")
    return "\n".join(lines)


def _brief(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, dict | list) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."
