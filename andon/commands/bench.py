"""`andon bench`: speed against error of the GL engine's settings, with baselines."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"expected sizes within 16–8192, got {text!r}")
    return w, h


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="a run under a minute")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--out", default="andon-bench", help="folder for the table, plot, cache")
    parser.add_argument(
        "--resolutions",
        type=lambda s: [_size(x) for x in s.split(",")],
        help="per-eye sizes, e.g. 640x480,1280x1024",
    )
    parser.add_argument("--frames", type=int, help="timed frames per setting")
    parser.add_argument(
        "--e2e",
        action="store_true",
        help="also run the end-to-end loopback benchmark (client + service); on by default "
        "without --quick",
    )


def run(args: argparse.Namespace) -> int:
    from andon.engine.bench import FULL_ROWS, QUICK_ROWS, Bench, plot, table
    from andon.progress import Progress

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        sizes = args.resolutions or [(640, 480)]
        bench = Bench(
            out, sizes, QUICK_ROWS, frames=args.frames or 12, warmup=3, large_rows=QUICK_ROWS[:2]
        )
    else:
        sizes = args.resolutions or [(640, 480), (1280, 1024)]
        bench = Bench(out, sizes, FULL_ROWS, frames=args.frames or 60, warmup=8)
    with Progress("bench") as bar:
        bench.progress = bar.update
        result = bench.run()
    if args.e2e or not args.quick:
        from andon.client.loopback_bench import run_loopback

        frames = 30 if args.quick else 150
        result["end_to_end"] = run_loopback(out / "scene" / "scene.json", frames=frames)
    (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    text = table(result)
    if "end_to_end" in result:
        text += "\n\n" + e2e_table(result["end_to_end"])
    (out / "bench.md").write_text(text + "\n")
    plot(result, out / "bench.png")
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        m = result["machine"]
        print(f"{m['renderer']} on {m['cpu']} ({m['cores']} cores)\n")
        print(text)
        print(f"\nwritten: {out / 'bench.json'}, {out / 'bench.md'}, {out / 'bench.png'}")
    return 0


def e2e_table(e2e: dict[str, object]) -> str:
    """The end-to-end rows as a Markdown table."""
    lines = [
        "End to end on loopback (HMD client → service → client, stereo, JPEG both ways)",
        "",
        "| renderer | resolution | stereo fps | RTT p50 ms | p95 | p99 | server render ms |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    rows = e2e["rows"]
    assert isinstance(rows, list)
    for r in rows:
        w, h = r["resolution"]
        name = "GL engine" if r["renderer"] == "gl" else "null (codec-only floor)"
        lines.append(
            f"| {name} | {w}×{h} | {r['fps']:.1f} | {r['rtt_ms_p50']:.1f} | "
            f"{r['rtt_ms_p95']:.1f} | {r['rtt_ms_p99']:.1f} | {r['server_render_ms_median']:.1f} |"
        )
    return "\n".join(lines)
