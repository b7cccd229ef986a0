"""Object benchmark (PU-GAN protocol, docs/benchmarks.md "Objects"): 2048 points in, rate*2048 out.

Layout of the data folder (`DATA/pugan/`): meshes/NAME.off, input_2048/NAME.xyz, gt_4x/NAME.xyz,
gt_16x/NAME.xyz, all in the mesh frame. Each method's outputs are written as
OUT/<method>_<rate>x/NAME.xyz (%.6f, the reference's format) and the scores are computed on
the files as written, so `bench/objects/score.py --pred OUT/<method>_<rate>x --rate R` gives
the same figures.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.bench.metrics import MeshDistance, object_scores, object_split_mean
from pipeline.errors import InputError

N_INPUT = 2048
GT_DIRS = {4: "gt_4x", 16: "gt_16x"}
XYZ_FMT = "%.6f"

# Grad-PU (pretrained PU-GAN checkpoint, CPU port): docs/benchmarks.md's dev-split figures, x1e-3.
# Fixed reference rows: Grad-PU is not run by this command.
GRADPU_ROWS = {
    4: dict(CD=0.258, HD=2.568, P2F=1.864, seconds=4.8),
    16: dict(CD=0.119, HD=2.545, P2F=2.086, seconds=29.9),
}
GRADPU_LABEL = "Grad-PU, pretrained, the same {n} shapes (docs/benchmarks.md, not run here)"

# Grad-PU's and midpoint's per-shape figures (the benchmark's rows, shape by shape: a file the
# benchmark ships beside its data, `bench objects --reference FILE`) make a split's reference rows
# that split's means.

# The honest loop (issue 27): every setting of the object path is chosen on "tune" and reported
# on "report", so a gain measured on "report" is one on shapes the choice never saw. The 14 dev
# shapes are split by kind of geometry, each kind on both sides, decided from the shapes alone
# (before any per-shape score was looked at):
#   thin / limbed (legs, fingers, fins): tune cow, m329 (hand), m60 (fish, fins);
#                                        report camel, m88 (dog), m333 (hand, thumb up)
#   smooth / blobby:                     tune duck, m32 (bird: thin tail sheet, feet);
#                                        report kitten, m355 (head)
#   sharp / mechanical and holed:        tune casting (CAD, thin walls, a hole), eight (genus 2);
#                                        report fandisk (CAD, creases), genus3 (genus 3, rims)
SPLITS = {
    "tune": ("cow", "m329", "m60", "duck", "m32", "casting", "eight"),
    "report": ("camel", "m88", "m333", "kitten", "m355", "fandisk", "genus3"),
}
SPLIT_NAMES = ("all", *SPLITS)

Method = Callable[[np.ndarray, int], tuple[np.ndarray, dict]]


def pugan_dir(data: str | os.PathLike) -> Path:
    """DATA/pugan after checking it holds what the protocol reads."""
    root = Path(data) / "pugan"
    missing = [d for d in ("meshes", "input_2048", *GT_DIRS.values()) if not (root / d).is_dir()]
    if missing:
        raise InputError(
            f"data dir {data} has no PU-GAN split: {root} lacks {', '.join(missing)} (give --data DIR holding pugan/)"
        )
    return root


def dev_shapes(root: Path) -> list[str]:
    return sorted(f[:-4] for f in os.listdir(root / "meshes") if f.endswith(".off"))


def split_shapes(root: Path, split: str) -> list[str]:
    """The shapes of a split ("all": every mesh in root/meshes); InputError if the data lack one."""
    known = dev_shapes(root)
    if split == "all":
        return known
    if split not in SPLITS:
        raise InputError(f"split must be one of {', '.join(SPLIT_NAMES)}, got {split!r}")
    missing = [s for s in SPLITS[split] if s not in known]
    if missing:
        raise InputError(f"split {split} needs shape(s) {' '.join(missing)}, which {root / 'meshes'} lacks")
    return list(SPLITS[split])


def reference_rows(shapes: list[str], path: str | os.PathLike | None = None) -> dict:
    """{"gradpu_<r>x": {CD, HD, P2F (x1e-3), seconds, per_shape}} over `shapes`: from the per-shape
    reference file `path` when it covers them all (P2F the mean of per-shape means: equal counts), else
    docs/benchmarks.md's 14-shape rows when `shapes` are those 14, else {}."""
    out = {}
    try:
        runs = json.loads(Path(path).read_text())["runs"] if path else {}
    except (OSError, ValueError, KeyError):
        runs = {}
    for rate, row in GRADPU_ROWS.items():
        per = runs.get(f"gradpu_{rate}x", {}).get("per_shape", {})
        if all(s in per for s in shapes):
            mean = {k: float(np.mean([per[s][k] for s in shapes])) * 1e3 for k in ("CD", "HD", "P2F")}
            out[f"gradpu_{rate}x"] = dict(mean, seconds=row["seconds"], per_shape={s: per[s] for s in shapes})
        elif len(shapes) == 14:
            out[f"gradpu_{rate}x"] = dict(row, per_shape={})
    return out


def load_xyz(path: str | os.PathLike) -> np.ndarray:
    """(N,3) float64 from a whitespace text file (first 3 columns), as the reference reads it."""
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read points from {path}: {exc}") from None
    if a.shape[1] < 3:
        raise InputError(f"{path}: expected at least 3 columns, got shape {a.shape}")
    return a[:, :3]


def run_objects(
    data: str | os.PathLike,
    rates: list[int],
    methods: dict[str, Method],
    out_dir: Path,
    shapes: list[str] | None = None,
    log: Callable[[str], None] = print,
    split: str = "all",
    reference: str | os.PathLike | None = None,
) -> dict:
    """Run and score every (rate, method) on the chosen shapes (`shapes`, else the split's);
    `reference`: the per-shape reference file of reference_rows (None: the fixed 14-shape rows).

    methods: name -> f(points (2048,3) float64, rate) -> (points (M,3), stage timings dict).
    Each method runs once on the first shape before anything is timed (a warm-up).
    Returns {"runs": {"<method>_<rate>x": {...per_shape, mean...}}, ...}; values raw (not x1e-3).
    """
    root = pugan_dir(data)
    known = dev_shapes(root)
    names = list(shapes) if shapes else split_shapes(root, split)
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise InputError(f"unknown shape(s) {' '.join(unknown)}; {root / 'meshes'} has: {' '.join(known)}")
    bad_rates = [r for r in rates if r not in GT_DIRS]
    if bad_rates:
        raise InputError(f"rate(s) {bad_rates} have no ground truth; choose from {sorted(GT_DIRS)}")
    inputs = {s: load_xyz(root / "input_2048" / f"{s}.xyz") for s in names}
    meshes = {s: MeshDistance.from_file(root / "meshes" / f"{s}.off") for s in names}
    runs = {}
    warmed = set()
    for rate in rates:
        gts = {s: load_xyz(root / GT_DIRS[rate] / f"{s}.xyz") for s in names}
        for meth, fn in methods.items():
            if meth == "midpoint_4x4x" and rate == 4:
                log("midpoint_4x4x is a 16x method: skipped at 4x")
                continue
            key = f"{meth}_{rate}x"
            run_dir = out_dir / key
            run_dir.mkdir(parents=True, exist_ok=True)
            if meth not in warmed:  # JIT / cache loading is start-up, not compute (issue 9)
                fn(inputs[names[0]], rate)
                warmed.add(meth)
            runs[key] = _run_method(
                key, meth, fn, rate, run_dir, {s: (inputs[s], gts[s], meshes[s]) for s in names}, log
            )
    refs = reference_rows(names, reference)
    return dict(
        data=str(root.resolve()),
        split=split if not shapes else "shapes",
        shapes=names,
        runs=runs,
        convention="CD/HD: squared NN distances, pred and gt each in their own unit sphere; "
        "P2F: Euclidean point-to-mesh distance in the mesh frame; CD/HD averaged over "
        "shapes, P2F pooled over all points; raw values (tables x1e-3)",
        reference_rows={
            k: dict(label=GRADPU_LABEL.format(n=len(names)), rate=int(k[7:-1]), x1e3=v) for k, v in refs.items()
        },
    )


def _run_method(key: str, meth: str, fn: Method, rate: int, run_dir: Path, shapes: dict, log) -> dict:
    """Run fn at rate on every shape (name -> (input (2048, 3), gt (M, 3), MeshDistance)), write
    run_dir/NAME.xyz and score the files as written; the run's entry of run_objects' "runs"."""
    per, pooled, stages = {}, [], {}
    for s, (points, gt, mesh) in shapes.items():
        t0 = time.perf_counter()
        pred, timings = fn(points, rate)
        dt = time.perf_counter() - t0
        path = run_dir / f"{s}.xyz"
        np.savetxt(path, np.asarray(pred, np.float64)[:, :3], fmt=XYZ_FMT)
        # score the file as written (6 decimals), exactly what the reference scorer reads
        r, p2f = object_scores(load_xyz(path), gt, mesh)
        r.update(count_ok=r["n_pred"] == rate * N_INPUT, seconds=dt)
        per[s] = r
        pooled.append(p2f)
        for k, v in (timings or {}).items():
            stages[k] = stages.get(k, 0.0) + float(v) / len(shapes)
        log(
            f"{key:18s} {s:10s} CD={r['CD'] * 1e3:7.3f} HD={r['HD'] * 1e3:7.3f} "
            f"P2F={r['P2F'] * 1e3:7.3f} n={r['n_pred']}{'' if r['count_ok'] else ' !'} {dt:6.2f}s"
        )
    mean = object_split_mean(per, pooled)
    mean.update(
        all_counts_ok=all(r["count_ok"] for r in per.values()),
        seconds_per_shape=float(np.mean([r["seconds"] for r in per.values()])),
    )
    return dict(
        method=meth,
        rate=rate,
        out_dir=str(run_dir.resolve()),
        expected_points=rate * N_INPUT,
        per_shape=per,
        mean=mean,
        stage_seconds_per_shape=stages,
    )


def format_table(res: dict) -> str:
    """Markdown table, one row per rate and method, values x1e-3."""
    L = [
        f"Objects, {len(res['shapes'])} shapes, split {res.get('split', 'all')} "
        "(x1e-3; s/shape = the method call only)",
        "",
        "| rate | method | CD | HD | P2F | s/shape | counts |",
        "|---|---|---|---|---|---|---|",
    ]
    refs = res.get("reference_rows", {})
    rates = sorted({r["rate"] for r in res["runs"].values()})
    for rate in rates:
        for run in (r for r in res["runs"].values() if r["rate"] == rate):
            m = run["mean"]
            L.append(
                f"| {rate}x | {run['method']} | {m['CD'] * 1e3:.3f} | {m['HD'] * 1e3:.3f} | "
                f"{m['P2F'] * 1e3:.3f} | {m['seconds_per_shape']:.2f} | "
                f"{'ok' if m['all_counts_ok'] else 'WRONG'} |"
            )
        ref = refs.get(f"gradpu_{rate}x")
        if ref:
            g = ref["x1e3"]
            L.append(
                f"| {rate}x | {ref['label']} | {g['CD']:.3f} | {g['HD']:.3f} | {g['P2F']:.3f} | "
                f"{g['seconds']:.1f} | – |"
            )
    for run in res["runs"].values():
        bad = [s for s, r in run["per_shape"].items() if not r["count_ok"]]
        if bad:
            L.append(
                f"\nWRONG POINT COUNT in {run['method']} {run['rate']}x "
                f"(expected {run['expected_points']}): {' '.join(bad)}"
            )
    return "\n".join(L)


def format_per_shape(res: dict) -> str:
    """Markdown table per rate: CD / HD (x1e-3) of each shape for every method (and Grad-PU's
    where the reference file has it)."""
    L = []
    refs = res.get("reference_rows", {})
    for rate in sorted({r["rate"] for r in res["runs"].values()}):
        runs = [r for r in res["runs"].values() if r["rate"] == rate]
        ref = refs.get(f"gradpu_{rate}x", {}).get("x1e3", {}).get("per_shape") or {}
        cols = [r["method"] for r in runs] + (["Grad-PU"] if ref else [])
        L += ["", f"{rate}x, CD / HD per shape (x1e-3)", "", "| shape | " + " | ".join(cols) + " |"]
        L.append("|---" * (len(cols) + 1) + "|")
        for s in res["shapes"]:
            cells = [f"{r['per_shape'][s]['CD'] * 1e3:.3f} / {r['per_shape'][s]['HD'] * 1e3:.3f}" for r in runs]
            if ref:
                cells.append(f"{ref[s]['CD'] * 1e3:.3f} / {ref[s]['HD'] * 1e3:.3f}")
            L.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(L)
