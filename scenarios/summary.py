"""What a data-set root holds: frames, pairs, sequences, objects per class, time span, who sees what."""
from __future__ import annotations

from collections import Counter

from .calib import SPD
from .classes import CLASSES
from .dataset import INFRASTRUCTURE, VEHICLE, Dataset


def summarize(dataset: Dataset) -> dict:
    """A JSON-ready summary; reads every label file once. Unreadable labels are listed, not fatal."""
    objects = {VEHICLE: Counter(), INFRASTRUCTURE: Counter()}
    tracks = {VEHICLE: {}, INFRASTRUCTURE: {}}
    problems: list[str] = []
    for side in (VEHICLE, INFRASTRUCTURE):
        for frame in dataset.frames[side].values():
            labels = dataset.labels(frame)
            problems.extend(labels.problems)
            for o in labels.objects:
                key = o.category or "ignored"
                objects[side][key] += 1
                if o.track_id is not None:
                    tracks[side].setdefault(key, set()).add(o.track_id)
    sequences = []
    for seq in dataset.sequences:
        pairs = dataset.sequence_pairs(seq)
        sides = Counter()
        for pair in pairs:
            labels = dataset.cooperative_labels(pair)
            problems.extend(labels.problems)
            sides.update(o.from_side for o in labels.objects)
        known = sum(sides[s] for s in ("veh", "inf", "coop"))
        stamps = [f.pointcloud_timestamp for f in dataset.sequence_frames(VEHICLE, seq)]
        sequences.append({
            "sequence": seq,
            "vehicle_frames": len(stamps),
            "infrastructure_frames": len(dataset.sequence_frames(INFRASTRUCTURE, seq)),
            "cooperative_pairs": len(pairs),
            "duration_s": (max(stamps) - min(stamps)) / 1e6 if stamps else 0.0,
            "cooperative_objects": sum(sides.values()),
            "from_side": {s: sides[s] for s in ("veh", "inf", "coop")},
            # None where the labels carry no from_side (DAIR-V2X-C)
            "infra_only_share": sides["inf"] / known if known else None,
        })

    def span(side: str) -> dict:
        stamps = [f.pointcloud_timestamp for f in dataset.frames[side].values()]
        if not stamps:
            return {"start_us": None, "end_us": None, "seconds": 0.0}
        return {"start_us": min(stamps), "end_us": max(stamps), "seconds": (max(stamps) - min(stamps)) / 1e6}

    order = lambda c: {k: c[k] for k in (*CLASSES, "ignored") if c[k]}  # noqa: E731
    return {
        "root": str(dataset.root),
        "variant": dataset.variant,
        "vehicle_frames": len(dataset.frames[VEHICLE]),
        "infrastructure_frames": len(dataset.frames[INFRASTRUCTURE]),
        "cooperative_pairs": len(dataset.pairs),
        "sequences": len(dataset.sequences),
        "objects_by_class": {"vehicle": order(objects[VEHICLE]), "infrastructure": order(objects[INFRASTRUCTURE])},
        "tracks_by_class": {side_name: {k: len(v) for k, v in tracks[side].items()}
                            for side_name, side in (("vehicle", VEHICLE), ("infrastructure", INFRASTRUCTURE))},
        "time_span": {"vehicle": span(VEHICLE), "infrastructure": span(INFRASTRUCTURE)},
        "infra_only_share": {str(s["sequence"]): s["infra_only_share"] for s in sequences},
        "per_sequence": sequences,
        "label_problems": {"count": len(problems), "first": problems[:5]},
        "offsets_apply_to": "T_inf_veh translation" if dataset.variant == SPD else "infrastructure world translation",
    }


def format_summary(s: dict) -> str:
    lines = [f"{s['root']}  ({s['variant']})",
             f"  frames: vehicle {s['vehicle_frames']}, infrastructure {s['infrastructure_frames']}; "
             f"cooperative pairs {s['cooperative_pairs']}; sequences {s['sequences']}"]
    for side in ("vehicle", "infrastructure"):
        span = s["time_span"][side]
        counts = ", ".join(f"{k} {v}" for k, v in s["objects_by_class"][side].items()) or "none"
        tracks = ", ".join(f"{k} {v}" for k, v in s["tracks_by_class"][side].items())
        lines.append(f"  {side}: {span['seconds']:.1f} s from {span['start_us']} us; objects {counts}"
                     + (f"; tracks {tracks}" if tracks else ""))
    lines.append("  sequence  veh-frames  inf-frames  pairs  coop-objects  veh / inf / both  infra-only")
    for q in s["per_sequence"]:
        share = "n/a" if q["infra_only_share"] is None else f"{100 * q['infra_only_share']:.1f} %"
        fs = q["from_side"]
        lines.append(f"  {str(q['sequence']):>8}  {q['vehicle_frames']:>10}  {q['infrastructure_frames']:>10}  "
                     f"{q['cooperative_pairs']:>5}  {q['cooperative_objects']:>12}  "
                     f"{fs['veh']:>4} / {fs['inf']} / {fs['coop']}  {share:>10}")
    if s["label_problems"]["count"]:
        lines.append(f"  label problems: {s['label_problems']['count']}, first: {s['label_problems']['first'][0]}")
    return "\n".join(lines)
