"""``impctl diff A B``: what changed between two recordings, where, and by how much.

Per key (relative to each file's session prefix, so a replay under another prefix compares with its
original), messages are aligned by ``(seq, source, occurrence)``; a message that repeats the previous one
of the same seq and source byte for byte (a lockstep re-send) is counted as a repeat and not aligned.
Keys chosen with ``align_time`` are aligned instead by nearest publish time (the robot clock) within
``time_bound_s``, one to one. Every field of every aligned pair is compared (numbers with the tolerances
of ``tolerances.py``, everything else exactly). The report gives, per key: matched, unmatched and
repeated messages, dropped steps (seq gaps on stream keys), timing (rate, interval jitter) of both files,
and per differing field the largest absolute and relative difference, where it was, how many pairs
exceed the tolerance and the first seq where it did; over all keys the worst fields and the first
divergence. Exit code 0: within tolerance; 1: not (or keys or messages missing on one side, unless
allowed); errors (unreadable files, schemas that do not match, a selection that matches no key) are
``RecordingError``.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.playback.flatten import MISSING, Columns, flatten, read_seq_source
from services.playback.info import DEFAULT_STREAM_KEYS
from services.playback.source import Recording, RecordingError, open_recording
from services.playback.tolerances import Tolerances, glob_match
from services.recorder.keys import canonical_key, relative_key


@dataclass
class DiffOptions:
    tolerances: Tolerances = field(default_factory=Tolerances)
    keys: list[str] = field(default_factory=list)
    """Globs of relative keys to compare (empty: every key)."""
    exclude_keys: list[str] = field(default_factory=list)
    align_time: list[str] = field(default_factory=list)
    """Globs of keys aligned by nearest publish time instead of seq."""
    time_bound_s: float = 0.0005
    allow_missing_keys: bool = False
    allow_unmatched: bool = False
    prefix_a: str | None = None
    prefix_b: str | None = None
    top: int = 10
    stream_keys: tuple[str, ...] = DEFAULT_STREAM_KEYS


@dataclass
class Table:
    """The messages of one key in file order: headers and raw payloads (fields are decoded only where needed)."""

    n: int
    seq: np.ndarray
    source: list[str]
    log_time: np.ndarray
    publish_time: np.ndarray
    payloads: list[bytes]
    undecodable: int


def build_table(log_times: list[int], publish_times: list[int], payloads: list[bytes]) -> Table:
    seqs, sources, bad = [], [], 0
    for payload in payloads:
        head = read_seq_source(payload)
        if head is None:
            bad += 1
            head = (-1, "")
        seqs.append(head[0])
        sources.append(head[1])
    return Table(n=len(payloads), seq=np.asarray(seqs, dtype=np.int64), source=sources,
                 log_time=np.asarray(log_times, dtype=np.int64), publish_time=np.asarray(publish_times, dtype=np.int64),
                 payloads=payloads, undecodable=bad)


@dataclass
class Side:
    recording: Recording
    prefix: str
    tables: dict[str, Table]
    schemas: dict[str, set[str]]


def _selected(key: str, options: DiffOptions) -> bool:
    if options.keys and not any(glob_match(p, key) for p in options.keys):
        return False
    return not any(glob_match(p, key) for p in options.exclude_keys)


def _load(recording: Recording, prefix: str, options: DiffOptions) -> Side:
    channels = {}
    schemas: dict[str, set[str]] = defaultdict(set)
    for cid, channel in recording.channels.items():
        if channel.derived:
            continue
        key = relative_key(channel.topic, prefix)
        schemas[key].add(channel.schema_name)
        if _selected(key, options):
            channels[cid] = key
    columns: dict[str, tuple[list[int], list[int], list[bytes]]] = {key: ([], [], []) for key in channels.values()}
    for channel_id, log_time, publish_time, data in recording.raw_messages(channels):
        lists = columns[channels[channel_id]]
        lists[0].append(log_time)
        lists[1].append(publish_time)
        lists[2].append(data)
    return Side(recording, prefix, {key: build_table(*lists) for key, lists in columns.items()}, dict(schemas))


# -- alignment --------------------------------------------------------------------------------------


def _keys_by_seq(t: Table) -> tuple[list[tuple], int]:
    """Alignment keys of every message (None for repeats) and the number of repeats."""
    counts: dict[tuple[int, str], int] = {}
    first: dict[tuple[int, str], bytes] = {}
    last: dict[tuple[int, str], bytes] = {}
    out: list[tuple | None] = []
    repeats = 0
    for seq, source, payload in zip(t.seq.tolist(), t.source, t.payloads, strict=True):
        k = (seq, source)
        if k in first and payload == last[k]:
            out.append(None)
            repeats += 1
            continue
        occurrence = counts.get(k, 0)
        counts[k] = occurrence + 1
        first.setdefault(k, payload)
        last[k] = payload
        out.append((seq, source, occurrence))
    return out, repeats


def align_by_seq(a: Table, b: Table) -> dict[str, Any]:
    keys_a, repeats_a = _keys_by_seq(a)
    keys_b, repeats_b = _keys_by_seq(b)
    index_b = {k: i for i, k in enumerate(keys_b) if k is not None}
    ia, ib, unmatched_a = [], [], []
    for i, k in enumerate(keys_a):
        if k is None:
            continue
        j = index_b.pop(k, None)
        if j is None:
            unmatched_a.append(i)
        else:
            ia.append(i)
            ib.append(j)
    unmatched_b = sorted(index_b.values())
    return {"ia": np.asarray(ia, dtype=np.int64), "ib": np.asarray(ib, dtype=np.int64), "unmatched_a": unmatched_a,
            "unmatched_b": unmatched_b, "repeats_a": repeats_a, "repeats_b": repeats_b}


def align_by_time(a: Table, b: Table, bound_s: float) -> dict[str, Any]:
    """Nearest publish time within ``bound_s``, one to one (the closer pair wins a contested message)."""
    bound = int(bound_s * 1e9)
    order_b = np.argsort(b.publish_time, kind="stable")
    tb = b.publish_time[order_b]
    ia, ib = [], []
    if len(tb):
        pos = np.clip(np.searchsorted(tb, a.publish_time), 1, max(len(tb) - 1, 1))
        left = np.clip(pos - 1, 0, len(tb) - 1)
        right = np.clip(pos, 0, len(tb) - 1)
        dl = np.abs(a.publish_time - tb[left])
        dr = np.abs(a.publish_time - tb[right])
        nearest = np.where(dr < dl, right, left)
        distance = np.minimum(dl, dr)
        taken: set[int] = set()
        for i in np.argsort(distance, kind="stable").tolist():
            j = int(nearest[i])
            if distance[i] <= bound and j not in taken:
                taken.add(j)
                ia.append(i)
                ib.append(int(order_b[j]))
        pairs = sorted(zip(ia, ib, strict=True))
        ia, ib = [p[0] for p in pairs], [p[1] for p in pairs]
    matched_b = set(ib)
    return {"ia": np.asarray(ia, dtype=np.int64), "ib": np.asarray(ib, dtype=np.int64),
            "unmatched_a": sorted(set(range(a.n)) - set(ia)), "unmatched_b": [j for j in range(b.n) if j not in matched_b],
            "repeats_a": 0, "repeats_b": 0}


# -- per-file figures -------------------------------------------------------------------------------


def timing(t: Table) -> dict[str, Any]:
    if t.n < 2:
        return {"messages": t.n, "rate_hz": None, "interval_median_ms": None, "jitter_std_ms": None, "jitter_p99_ms": None}
    intervals = np.diff(t.log_time) * 1e-6
    span = (t.log_time[-1] - t.log_time[0]) * 1e-9
    median = float(np.median(intervals))
    return {"messages": t.n, "rate_hz": (t.n - 1) / span if span > 0 else None, "interval_median_ms": median,
            "jitter_std_ms": float(np.std(intervals)), "jitter_p99_ms": float(np.percentile(np.abs(intervals - median), 99))}


def dropped(t: Table) -> dict[str, Any]:
    """Steps missing between the first and last seq of each source (stream keys)."""
    missing = 0
    gaps = 0
    for source in set(t.source):
        seqs = np.unique(t.seq[np.fromiter((s == source for s in t.source), dtype=bool, count=t.n)])
        if len(seqs) > 1:
            steps = np.diff(seqs)
            missing += int(np.sum(steps - 1))
            gaps += int(np.count_nonzero(steps > 1))
    return {"missing": missing, "gaps": gaps}


# -- comparison -------------------------------------------------------------------------------------


def _compare_fields(key: str, a: Table, b: Table, ia: np.ndarray, ib: np.ndarray, tolerances: Tolerances) -> dict:
    """Field statistics over the aligned pairs; byte-identical pairs are equal in every field, so only the
    others are decoded."""
    pa, pb = a.payloads, b.payloads
    same = np.fromiter((pa[i] == pb[j] for i, j in zip(ia.tolist(), ib.tolist(), strict=True)), dtype=bool, count=len(ia))
    rows = np.nonzero(~same)[0]
    if len(rows):
        ca, cb = flatten([pa[i] for i in ia[rows].tolist()]), flatten([pb[j] for j in ib[rows].tolist()])
    elif len(ia):  # every pair identical: decode one for the list of fields compared
        ca = cb = flatten([pa[int(ia[0])]])
    else:
        ca = cb = Columns(n=0)
    seq = a.seq[ia[rows]]
    n = len(rows)
    fields: dict[str, dict[str, Any]] = {}
    compared = ignored = 0
    for path in sorted(set(ca.numeric) | set(cb.numeric)):
        name = f"{key}.{path}"
        if tolerances.ignored(name):
            ignored += 1
            continue
        compared += 1
        if not n:
            continue
        av = ca.numeric[path] if path in ca.numeric else np.full(n, np.nan)
        bv = cb.numeric[path] if path in cb.numeric else np.full(n, np.nan)
        nan_a, nan_b = np.isnan(av), np.isnan(bv)
        one_missing = nan_a ^ nan_b
        with np.errstate(invalid="ignore"):
            d = np.abs(av - bv)
            scale = np.maximum(np.abs(av), np.abs(bv))
        rule = tolerances.lookup(name)
        abs_tol, rel_tol = (rule.abs, rule.rel) if rule else (0.0, 0.0)
        with np.errstate(invalid="ignore"):
            exceed = (d > np.maximum(abs_tol, rel_tol * scale)) | one_missing
        finite = ~(nan_a | nan_b)
        max_abs = float(d[finite].max()) if finite.any() else 0.0
        count = int(exceed.sum())
        if max_abs == 0.0 and count == 0:
            continue
        at = int(np.argmax(np.where(finite, d, -1.0))) if finite.any() else int(np.argmax(exceed))
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.where(scale > 0, d / scale, 0.0)
        max_rel = float(rel[finite].max()) if finite.any() else 0.0
        first = int(np.argmax(exceed)) if count else None
        fields[path] = {
            "kind": "numeric", "max_abs": max_abs, "max_rel": max_rel, "at_seq": int(seq[at]),
            "a": _num(av[at]), "b": _num(bv[at]), "exceeding": count, "missing_one_side": int(one_missing.sum()),
            "first_divergent_seq": None if first is None else int(seq[first]), "abs_tol": abs_tol, "rel_tol": rel_tol,
        }
    for path in sorted(set(ca.exact) | set(cb.exact)):
        name = f"{key}.{path}"
        if tolerances.ignored(name):
            ignored += 1
            continue
        compared += 1
        if not n:
            continue
        av = ca.exact[path] if path in ca.exact else np.full(n, MISSING, dtype=object)
        bv = cb.exact[path] if path in cb.exact else np.full(n, MISSING, dtype=object)
        differs = np.fromiter((x != y for x, y in zip(av, bv, strict=True)), dtype=bool, count=n)
        count = int(differs.sum())
        if not count:
            continue
        first = int(np.argmax(differs))
        fields[path] = {"kind": "exact", "exceeding": count, "first_divergent_seq": int(seq[first]),
                        "at_seq": int(seq[first]), "a": _plain(av[first]), "b": _plain(bv[first])}
    return {"fields": fields, "compared": compared, "ignored": ignored, "identical_pairs": int(same.sum()),
            "undecodable_a": len(ca.undecodable) if n else 0, "undecodable_b": len(cb.undecodable) if n else 0}


def _num(x: float) -> float | None:
    return None if np.isnan(x) else float(x)


def _plain(x: Any) -> Any:
    if x is MISSING:
        return "<missing>"
    if isinstance(x, tuple):
        return list(x)
    return x


def _sides(path_a: str | Path, path_b: str | Path, options: DiffOptions) -> tuple[Side, Side]:
    rec_a = open_recording(path_a)
    try:
        rec_b = open_recording(path_b)
    except RecordingError:
        rec_a.close()
        raise
    try:
        side_a = _load(rec_a, rec_a.prefix if options.prefix_a is None else options.prefix_a.strip("/"), options)
        side_b = _load(rec_b, rec_b.prefix if options.prefix_b is None else options.prefix_b.strip("/"), options)
    finally:
        rec_a.close()
        rec_b.close()
    return side_a, side_b


def diff(path_a: str | Path, path_b: str | Path, options: DiffOptions | None = None) -> dict[str, Any]:
    return diff_files(path_a, path_b, options)[0]


def diff_files(path_a: str | Path, path_b: str | Path, options: DiffOptions | None = None
               ) -> tuple[dict[str, Any], tuple[Side, Side]]:
    """The report, and both loaded sides (for a plot without reading the files again)."""
    options = options or DiffOptions()
    a, b = _sides(path_a, path_b, options)
    return _report(a, b, options), (a, b)


def _report(a: Side, b: Side, options: DiffOptions) -> dict[str, Any]:
    keys_a, keys_b = set(a.tables), set(b.tables)
    if not keys_a and not keys_b:
        wanted = " ".join(options.keys) or "(all)"
        known = sorted(set(a.schemas) | set(b.schemas))
        raise RecordingError(f"no key matches --keys {wanted} in either file (keys: {', '.join(known) or 'none'})")
    for key in sorted(keys_a & keys_b):
        sa = {s for s in a.schemas.get(key, set()) if s}
        sb = {s for s in b.schemas.get(key, set()) if s}
        if sa and sb and sa != sb:
            raise RecordingError(f"key {key} has schema {', '.join(sorted(sa))} in {a.recording.path} but "
                                 f"{', '.join(sorted(sb))} in {b.recording.path}: the schemas do not match")
    only_a, only_b = sorted(keys_a - keys_b), sorted(keys_b - keys_a)
    report_keys: dict[str, Any] = {}
    worst: list[dict[str, Any]] = []
    first_divergence: dict[str, Any] | None = None
    totals = defaultdict(int)
    for key in sorted(keys_a & keys_b):
        ta, tb = a.tables[key], b.tables[key]
        by_time = any(glob_match(p, key) for p in options.align_time)
        aligned = align_by_time(ta, tb, options.time_bound_s) if by_time else align_by_seq(ta, tb)
        compared = _compare_fields(key, ta, tb, aligned["ia"], aligned["ib"], options.tolerances)
        diverged = {p: f for p, f in compared["fields"].items() if f["exceeding"]}
        first_seq = min((f["first_divergent_seq"] for f in diverged.values()), default=None)
        stream = canonical_key(key) in options.stream_keys
        entry = {
            "align": "time" if by_time else "seq",
            "messages_a": ta.n, "messages_b": tb.n, "matched": int(len(aligned["ia"])),
            "unmatched_a": len(aligned["unmatched_a"]), "unmatched_b": len(aligned["unmatched_b"]),
            "unmatched_a_seqs": [int(ta.seq[i]) for i in aligned["unmatched_a"][:20]],
            "unmatched_b_seqs": [int(tb.seq[i]) for i in aligned["unmatched_b"][:20]],
            "repeats_a": aligned["repeats_a"], "repeats_b": aligned["repeats_b"],
            "identical_pairs": compared["identical_pairs"],
            "undecodable_a": ta.undecodable, "undecodable_b": tb.undecodable,
            "dropped_a": dropped(ta) if stream else None, "dropped_b": dropped(tb) if stream else None,
            "timing_a": timing(ta), "timing_b": timing(tb),
            "fields_compared": compared["compared"], "fields_ignored": compared["ignored"],
            "fields_differing": len(compared["fields"]), "fields_diverged": len(diverged),
            "first_divergent_seq": first_seq,
            "first_divergent_fields": sorted(p for p, f in diverged.items() if f["first_divergent_seq"] == first_seq),
            "fields": compared["fields"],
        }
        report_keys[key] = entry
        for name in ("matched", "unmatched_a", "unmatched_b", "fields_compared", "fields_diverged"):
            totals[name] += entry[name]
        for path, f in compared["fields"].items():
            worst.append({"key": key, "field": path, **{k: f.get(k) for k in
                                                       ("kind", "max_abs", "max_rel", "at_seq", "a", "b", "exceeding",
                                                        "first_divergent_seq")}})
        if first_seq is not None and (first_divergence is None or first_seq < first_divergence["seq"]):
            first_divergence = {"key": key, "seq": first_seq, "fields": entry["first_divergent_fields"]}
    worst.sort(key=lambda w: (w["exceeding"] > 0, w.get("max_rel") or (1.0 if w["kind"] == "exact" else 0.0),
                              w.get("max_abs") or 0.0), reverse=True)
    reasons = []
    if totals["fields_diverged"]:
        reasons.append(f"{totals['fields_diverged']} field(s) beyond tolerance")
    if (totals["unmatched_a"] or totals["unmatched_b"]) and not options.allow_unmatched:
        reasons.append(f"{totals['unmatched_a']} message(s) only in A, {totals['unmatched_b']} only in B")
    if (only_a or only_b) and not options.allow_missing_keys:
        reasons.append(f"keys only in A: {', '.join(only_a) or '-'}; only in B: {', '.join(only_b) or '-'}")
    return {
        "a": _side_summary(a), "b": _side_summary(b),
        "equal": not reasons, "exit_code": 1 if reasons else 0, "reasons": reasons,
        "tolerances": options.tolerances.as_dict(),
        "keys_compared": sorted(report_keys), "keys_only_in_a": only_a, "keys_only_in_b": only_b,
        "totals": dict(totals), "first_divergence": first_divergence, "worst": worst[: options.top], "keys": report_keys,
    }


def _side_summary(side: Side) -> dict[str, Any]:
    r = side.recording
    return {"file": str(r.path), "prefix": side.prefix, "messages": r.message_count, "duration_s": r.duration_s,
            "session_id": r.session.get("session_id"), "revision": r.session.get("revision")}


def format_report(report: dict[str, Any]) -> str:
    lines = [f"A  {report['a']['file']}  ({report['a']['messages']} messages, {report['a']['duration_s']:.2f} s)",
             f"B  {report['b']['file']}  ({report['b']['messages']} messages, {report['b']['duration_s']:.2f} s)"]
    if report["keys_only_in_a"] or report["keys_only_in_b"]:
        lines.append(f"keys only in A: {', '.join(report['keys_only_in_a']) or '-'}; "
                     f"only in B: {', '.join(report['keys_only_in_b']) or '-'}")
    lines += ["", f"{'key':<26}{'align':<6}{'matched':>9}{'only A':>8}{'only B':>8}{'rep A/B':>9}{'drop A/B':>10}"
                  f"{'rate A/B Hz':>16}{'jit99 A/B ms':>15}{'diverged':>10}{'first seq':>11}"]
    for key, k in report["keys"].items():
        drop = "-" if k["dropped_a"] is None else f"{k['dropped_a']['missing']}/{k['dropped_b']['missing']}"
        ra, rb = k["timing_a"]["rate_hz"], k["timing_b"]["rate_hz"]
        ja, jb = k["timing_a"]["jitter_p99_ms"], k["timing_b"]["jitter_p99_ms"]
        rate = "-" if ra is None or rb is None else f"{ra:.0f}/{rb:.0f}"
        jit = "-" if ja is None or jb is None else f"{ja:.2f}/{jb:.2f}"
        first = "-" if k["first_divergent_seq"] is None else str(k["first_divergent_seq"])
        lines.append(f"{key:<26}{k['align']:<6}{k['matched']:>9}{k['unmatched_a']:>8}{k['unmatched_b']:>8}"
                     f"{k['repeats_a']:>4}/{k['repeats_b']:<4}{drop:>10}{rate:>16}{jit:>15}"
                     f"{k['fields_diverged']:>4}/{k['fields_compared']:<5}{first:>11}")
    if report["worst"]:
        lines += ["", "worst differences:"]
        for w in report["worst"]:
            mark = "!" if w["exceeding"] else " "
            if w["kind"] == "numeric":
                lines.append(f" {mark} {w['key']}.{w['field']}: max |a-b| {w['max_abs']:.6g} (rel {w['max_rel']:.3g}) at seq "
                             f"{w['at_seq']} (a {w['a']}, b {w['b']}); {w['exceeding']} beyond tolerance"
                             + (f", first at seq {w['first_divergent_seq']}" if w["first_divergent_seq"] is not None else ""))
            else:
                lines.append(f" {mark} {w['key']}.{w['field']}: {w['exceeding']} differ, first at seq "
                             f"{w['first_divergent_seq']} (a {w['a']!r}, b {w['b']!r})")
    fd = report["first_divergence"]
    if fd:
        lines += ["", f"first divergence: {fd['key']} at seq {fd['seq']}: {', '.join(fd['fields'][:8])}"
                      + (" ..." if len(fd["fields"]) > 8 else "")]
    lines += ["", "within tolerance" if report["equal"] else "DIFFERENT: " + "; ".join(report["reasons"])]
    return "\n".join(lines)
