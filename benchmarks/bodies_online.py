#!/usr/bin/env python
"""The moving bodies' online tracks (``bodies.online``) against their final ones and TagSLAM's.

    python benchmarks/bodies_online.py --scratch DIR                      # test_4 15 18 23
    python benchmarks/bodies_online.py --setups test_4 --scratch DIR --reuse

Each TagSLAM setup with moving bodies is one ``tagslam optimize`` process
(:func:`tagslam_suite.run_tagslam`, the default config; ``--reuse``: the result folder already
in DIR); per moving body its online track (``bodies/<name>_online.tum``, each frame's pose as the
run knew it then) and its final one (``bodies/<name>.tum``, the body graph after the run) are
compared with TagSLAM's ``/tagslam/odom/body_<name>`` of the setup's ``reference.bag`` (TagSLAM's
own estimate, published frame by frame as it ran: not truth) and with each other, associated by
stamp within the setup's sync tolerance (:func:`tagslam.eval.agreement.track_agreement`, as the
suite compares the final tracks): RMS and largest position difference (cm), largest rotation
difference (deg), coverage; and the online graph's update times from ``report.json``.

Writes ``bodies_online.json`` and ``.md`` through ``provenance``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import provenance
import tagslam_suite

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETUPS = ["test_4", "test_15", "test_18", "test_23"]


def compare_bodies(src: Path, out: Path) -> dict[str, Any]:
    """Per moving body of the result ``out``: online vs TagSLAM, final vs TagSLAM, online vs
    final."""
    from tagslam.eval.agreement import track_agreement
    from tagslam.io.bodies import body_file, body_online_file
    from tagslam.io.formats import read_tum
    from tagslam.io.tagslam_reference import read_reference, reference_bag
    from tagslam.io.tagslam_setup import read_tagslam_setup

    bag = reference_bag(src)
    ref = read_reference(bag).tracks if bag is not None else {}
    sync = max(read_tagslam_setup(src).sync_tolerance_s, 1e-3)
    report = json.loads((out / "report.json").read_text())
    rows: dict[str, Any] = {}
    for name in report.get("moving_bodies") or {}:
        online, final = out / body_online_file(name), out / body_file(name)
        if not online.is_file():
            rows[name] = {"error": f"no {body_online_file(name)}"}
            continue
        on, fin = read_tum(online), read_tum(final)
        row: dict[str, Any] = {"online_frames": len(on[0]), "final_frames": len(fin[0])}
        row["online_vs_final"] = track_agreement(*on, *fin, sync)
        if name in ref:
            row["online_vs_reference"] = track_agreement(*on, *ref[name], sync)
            row["final_vs_reference"] = track_agreement(*fin, *ref[name], sync)
        rows[name] = row
    t = report["timings"]
    return {
        "bodies": rows,
        "update_ms_median": t.get("update_ms_median"),
        "bodies_update_ms_median": t.get("bodies_online_update_ms_median"),
        "bodies_update_ms_p99": t.get("bodies_online_update_ms_p99"),
        "bodies_update_ms_max": t.get("bodies_online_update_ms_max"),
        "counts": report.get("bodies_online"),
    }


def _cell(a: dict[str, Any] | None) -> str:
    if not a or a.get("rms_m") is None:
        return "-"
    rms, top = 100 * a["rms_m"], 100 * a["max_m"]
    n = f"{a['poses']} of {a['reference_poses']}"
    return f"{rms:.2f} / {top:.2f} cm, {a['max_deg']:.1f} deg ({n})"


def markdown(data: dict[str, Any]) -> str:
    lines = [
        "# Moving bodies online vs final vs TagSLAM (`benchmarks/bodies_online.py`)",
        "",
        "Position RMS / max, rotation max (poses compared of the second track's). TagSLAM's track",
        "is its own estimate as it ran (`/tagslam/odom/body_<name>`), not truth.",
        "",
        "| setup | body | frames online / final | online vs TagSLAM | final vs TagSLAM |"
        " online vs final | bodies' update ms median / p99 / max | map update ms median |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for setup, r in data["setups"].items():
        if "error" in r:
            lines.append(f"| {setup} | {r['error']} | | | | | | |")
            continue
        ms = "/".join(
            f"{r[k]:.2f}" if r.get(k) is not None else "-"
            for k in ("bodies_update_ms_median", "bodies_update_ms_p99", "bodies_update_ms_max")
        )
        map_ms = f"{r['update_ms_median']:.2f}" if r.get("update_ms_median") is not None else "-"
        for name, b in r["bodies"].items():
            if "error" in b:
                lines.append(f"| {setup} | {name} | {b['error']} | | | | | |")
                continue
            cells = [
                f"{b['online_frames']} / {b['final_frames']}",
                _cell(b.get("online_vs_reference")),
                _cell(b.get("final_vs_reference")),
                _cell(b.get("online_vs_final")),
            ]
            lines.append(f"| {setup} | {name} | " + " | ".join(cells) + f" | {ms} | {map_ms} |")
    return "\n".join(lines) + "\n\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--setups", nargs="+", default=SETUPS)
    ap.add_argument("--reuse", action="store_true", help="compare the results already in DIR")
    ap.add_argument("--timeout", type=float, default=tagslam_suite.DEFAULT_TIMEOUT_S)
    provenance.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "bodies_online", markdown)
    logging.basicConfig(level=logging.WARNING)
    run = provenance.start(__file__, argv, args.scratch)
    work = Path(args.scratch or ROOT / "benchmarks" / "data" / "bodies_online")
    t0 = time.perf_counter()
    out: dict[str, Any] = {}
    for _, src in tagslam_suite.setups(names=args.setups):
        res = work / src.name
        if not args.reuse:
            r = tagslam_suite.run_tagslam(src, res, False, args.timeout)
            if r["status"] != tagslam_suite.OK:
                out[src.name] = {"error": f"{r['status']}: {r['message']}"}
                continue
        out[src.name] = compare_bodies(src, res)
    data = {"setups": out, "elapsed_s": time.perf_counter() - t0}
    _, md = provenance.write(run, "bodies_online", data, markdown)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
