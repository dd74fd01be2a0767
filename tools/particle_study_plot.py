#!/usr/bin/env python3
"""Panels and table of the quality-vs-particles study (tools/particle_study.sh).

Reads, per run `study-{variant}-{N}` under --runs: the held-out summary
(heldout/summary.json), the training log (steps trained, final loss), the peak RSS of
the training process (peak_rss_kb) and, if given, `hdvpd bench --json` lines of the
dynamics step (--bench FILE, one line per variant x particle count). Writes into
--output: quality.png (held-out workspace SSIM, mean of t+1..t+4, vs particles),
step_time.png (dynamics step p50 vs particles), memory.png (training peak RSS vs
particles), study.md (the table) and study.json. Log2 particle axis; interlacer blue,
performer-pct red, gnn green; static (the baseline: each model's reconstruction not moved, mean over the
variants) grey dashes on the quality panel.

    python3 tools/particle_study_plot.py --runs trainer/runs/out/study \
        --bench docs/results/study/bench.jsonl --output docs/results/study

Standard library only (PNG by zlib).
"""

import argparse
import glob
import json
import math
import os
import statistics
import struct
import zlib

VARIANTS = ["interlacer", "performer-pct", "gnn"]
COLOURS = {"interlacer": (40, 90, 200), "performer-pct": (200, 50, 40), "gnn": (30, 150, 60)}
GREY = (150, 150, 150)

# 3x5 digits (rows top to bottom, 3 bits each, MSB left).
GLYPHS = {
    "0": [7, 5, 5, 5, 7], "1": [2, 6, 2, 2, 7], "2": [7, 1, 7, 4, 7], "3": [7, 1, 7, 1, 7],
    "4": [5, 5, 7, 1, 1], "5": [7, 4, 7, 1, 7], "6": [7, 4, 7, 5, 7], "7": [7, 1, 1, 1, 1],
    "8": [7, 5, 7, 5, 7], "9": [7, 5, 7, 1, 7], ".": [0, 0, 0, 0, 2], "-": [0, 0, 7, 0, 0],
}


class Canvas:
    def __init__(self, w, h):
        self.w, self.h = w, h
        self.px = bytearray([255] * (w * h * 3))

    def set(self, x, y, c):
        if 0 <= x < self.w and 0 <= y < self.h:
            i = (y * self.w + x) * 3
            self.px[i:i + 3] = bytes(c)

    def line(self, x0, y0, x1, y1, c, dash=0, width=1):
        n = max(abs(x1 - x0), abs(y1 - y0), 1)
        for i in range(n + 1):
            if dash and (i // dash) % 2:
                continue
            x = round(x0 + (x1 - x0) * i / n)
            y = round(y0 + (y1 - y0) * i / n)
            for d in range(-(width // 2), width - width // 2):
                self.set(x, y + d, c)
                self.set(x + d, y, c)

    def square(self, x, y, r, c):
        for dx in range(-r, r + 1):
            for dy in range(-r, r + 1):
                self.set(x + dx, y + dy, c)

    def text(self, x, y, s, c=(0, 0, 0), scale=2):
        for ch in s:
            g = GLYPHS.get(ch)
            if g:
                for row, bits in enumerate(g):
                    for col in range(3):
                        if bits >> (2 - col) & 1:
                            for sx in range(scale):
                                for sy in range(scale):
                                    self.set(x + col * scale + sx, y + row * scale + sy, c)
            x += 4 * scale

    def png(self, path):
        raw = b"".join(b"\x00" + bytes(self.px[y * self.w * 3:(y + 1) * self.w * 3])
                       for y in range(self.h))

        def chunk(tag, data):
            return (struct.pack(">I", len(data)) + tag + data
                    + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

        with open(path, "wb") as f:
            f.write(b"\x89PNG\r\n\x1a\n")
            f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", self.w, self.h, 8, 2, 0, 0, 0)))
            f.write(chunk(b"IDAT", zlib.compress(raw, 9)))
            f.write(chunk(b"IEND", b""))


def nice_ticks(lo, hi, n=5):
    span = hi - lo
    step = 10 ** math.floor(math.log10(span / n)) if span > 0 else 1
    for m in (1, 2, 5, 10):
        if span / (step * m) <= n:
            step *= m
            break
    t = math.floor(lo / step) * step
    out = []
    while t <= hi + 1e-12:
        out.append(t)
        t += step
    return out


def plot(path, series, xs_all, ylabel_digits=2, baseline=None):
    """series: {variant: [(particles, y)]}; baseline: [(particles, y)] grey dashes."""
    w, h, left, right, top, bottom = 640, 400, 70, 20, 20, 40
    c = Canvas(w, h)
    ys = [y for pts in series.values() for _, y in pts]
    if baseline:
        ys += [y for _, y in baseline]
    if not ys:
        return
    lo, hi = min(ys), max(ys)
    pad = (hi - lo) * 0.1 or abs(hi) * 0.1 or 1.0
    lo, hi = lo - pad, hi + pad
    lx0, lx1 = math.log2(min(xs_all)) - 0.3, math.log2(max(xs_all)) + 0.3

    def px(x):
        return round(left + (math.log2(x) - lx0) / (lx1 - lx0) * (w - left - right))

    def py(y):
        return round(h - bottom - (y - lo) / (hi - lo) * (h - top - bottom))

    c.line(left, h - bottom, w - right, h - bottom, (0, 0, 0))
    c.line(left, top, left, h - bottom, (0, 0, 0))
    for t in nice_ticks(lo, hi):
        if lo <= t <= hi:
            c.line(left, py(t), w - right, py(t), (225, 225, 225))
            c.text(4, py(t) - 5, f"{t:.{ylabel_digits}f}")
    for x in sorted(set(xs_all)):
        c.line(px(x), h - bottom, px(x), h - bottom + 5, (0, 0, 0))
        label = str(x)
        c.text(px(x) - len(label) * 4, h - bottom + 10, label)
    if baseline:
        pts = sorted(baseline)
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            c.line(px(x0), py(y0), px(x1), py(y1), GREY, dash=6, width=2)
        for x, y in pts:
            c.square(px(x), py(y), 2, GREY)
    for v, pts in series.items():
        pts = sorted(pts)
        col = COLOURS[v]
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            c.line(px(x0), py(y0), px(x1), py(y1), col, width=2)
        for x, y in pts:
            c.square(px(x), py(y), 4, col)
    c.png(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="trainer/runs/out/study")
    ap.add_argument("--bench", help="hdvpd bench --json lines (dynamics)")
    ap.add_argument("--output", required=True)
    args = ap.parse_args()
    os.makedirs(args.output, exist_ok=True)
    rows = []
    for d in sorted(glob.glob(os.path.join(args.runs, "study-*"))):
        name = os.path.basename(d)
        variant = next((v for v in VARIANTS if name.startswith(f"study-{v}-")), None)
        if variant is None:
            continue
        n = int(name.rsplit("-", 1)[1])
        row = {"variant": variant, "particles": n}
        log = os.path.join(d, f"{name}.jsonl")
        if os.path.exists(log):
            lines = [json.loads(l) for l in open(log) if l.strip()]
            if lines:
                row["steps"] = lines[-1]["step"]
                row["cpu_minutes"] = sum(l["cpu_seconds"] for l in lines) / 60
                tail = lines[-50:]
                row["loss_last50"] = statistics.fmean(l["loss"] for l in tail)
                row["step_s_median"] = statistics.median(l["seconds"] for l in lines)
        rss = os.path.join(d, "peak_rss_kb")
        if os.path.exists(rss):
            try:
                row["peak_rss_mb"] = int(open(rss).read().split()[-1]) / 1024
            except (ValueError, IndexError):
                pass
        summ = os.path.join(d, "heldout", "summary.json")
        if os.path.exists(summ):
            s = json.load(open(summ))
            steps = s["steps"]
            row["ssim_model"] = statistics.fmean(x["workspace_model_ssim"] for x in steps)
            row["ssim_static"] = statistics.fmean(x["workspace_static_ssim"] for x in steps)
            row["psnr_model"] = statistics.fmean(x["workspace_model_psnr"] for x in steps)
            row["psnr_static"] = statistics.fmean(x["workspace_static_psnr"] for x in steps)
            row["better"] = [x["workspace_model_better"] for x in steps]
            row["windows"] = s["windows"]
            rec = s["reconstruction"]
            row["recon_psnr"] = [rec["camera0"]["psnr"], rec["camera1"]["psnr"]]
            row["recon_ssim"] = [rec["camera0"]["ssim"], rec["camera1"]["ssim"]]
        rows.append(row)
    bench = {}
    if args.bench and os.path.exists(args.bench):
        for line in open(args.bench):
            line = line.strip()
            if line.startswith("{"):
                b = json.loads(line)
                bench[(b["variant"], b["particles"])] = b
    xs = sorted({r["particles"] for r in rows} | {n for _, n in bench})
    quality = {v: [(r["particles"], r["ssim_model"]) for r in rows
                   if r["variant"] == v and "ssim_model" in r] for v in VARIANTS}
    # Static = each model's own reconstruction, not moved: the mean over the variants.
    static_all = {}
    for r in rows:
        if "ssim_static" in r:
            static_all.setdefault(r["particles"], []).append(r["ssim_static"])
    static = {n: statistics.fmean(v) for n, v in static_all.items()}
    plot(os.path.join(args.output, "quality.png"), {v: p for v, p in quality.items() if p},
         [x for x in xs if any(x == p for v in quality.values() for p, _ in v)] or xs,
         ylabel_digits=3, baseline=sorted(static.items()))
    if bench:
        times = {v: [(n, b["p50_ms"]) for (bv, n), b in bench.items() if bv == v] for v in VARIANTS}
        plot(os.path.join(args.output, "step_time.png"), {v: p for v, p in times.items() if p},
             sorted({n for _, n in bench}), ylabel_digits=0)
    memory = {v: [(r["particles"], r["peak_rss_mb"]) for r in rows
                  if r["variant"] == v and "peak_rss_mb" in r] for v in VARIANTS}
    plot(os.path.join(args.output, "memory.png"), {v: p for v, p in memory.items() if p},
         [r["particles"] for r in rows] or xs, ylabel_digits=0)

    def f(x, d=2):
        return "–" if x is None else f"{x:.{d}f}"

    md = ["| variant | particles | steps in budget | CPU min | train loss (last 50) | "
          "recon PSNR cam 0 / 1 | recon SSIM cam 0 / 1 | predicted SSIM t+1..4 (model / static) | "
          "predicted PSNR t+1..4 (model / static) | better than static t+1..4 | peak RSS MB | "
          "dynamics step p50 ms (bench) |", "|" + "---|" * 12]
    for r in sorted(rows, key=lambda r: (VARIANTS.index(r["variant"]), r["particles"])):
        b = bench.get((r["variant"], r["particles"]))
        rec_p = r.get("recon_psnr", [None, None])
        rec_s = r.get("recon_ssim", [None, None])
        better = "/".join(str(x) for x in r.get("better", [])) or "–"
        md.append(
            f"| {r['variant']} | {r['particles']} | {r.get('steps', '–')} | {f(r.get('cpu_minutes'), 1)} | "
            f"{f(r.get('loss_last50'), 4)} | {f(rec_p[0])} / {f(rec_p[1])} | {f(rec_s[0], 3)} / {f(rec_s[1], 3)} | "
            f"{f(r.get('ssim_model'), 3)} / {f(r.get('ssim_static'), 3)} | "
            f"{f(r.get('psnr_model'))} / {f(r.get('psnr_static'))} | {better} of {r.get('windows', '–')} | "
            f"{f(r.get('peak_rss_mb'), 0)} | {f(b['p50_ms'] if b else None, 1)} |")
    extra = [n for (v, n) in bench if not any(r["particles"] == n for r in rows)]
    if extra:
        md.append("")
        md.append("Dynamics step p50 ms at further counts (bench only): " + "; ".join(
            f"{v} {n}: {bench[(v, n)]['p50_ms']:.1f}" for (v, n) in sorted(bench) if n in extra))
    open(os.path.join(args.output, "study.md"), "w").write("\n".join(md) + "\n")
    json.dump({"runs": rows, "bench": list(bench.values())},
              open(os.path.join(args.output, "study.json"), "w"), indent=1)
    print("\n".join(md))


if __name__ == "__main__":
    main()
