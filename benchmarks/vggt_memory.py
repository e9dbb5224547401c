"""Memory of the ``vggt`` history encoder at VGGT-1B's shape, with random weights (nothing downloads).

Two measurements, each in a fresh subprocess of this interpreter against the installed vggt:

1. Building: the peak resident set (the kernel's VmHWM) of ``VGGT()`` as the plain call builds
   it (aggregator plus camera, point, depth and track heads) and as
   ``VGGT(enable_camera=False, enable_point=False, enable_depth=False, enable_track=False)``
   builds it (the aggregator alone: what the adapter asks from_pretrained for where vggt takes
   these flags; vggt of March 2025 rejects them with a TypeError, reported as such). fp32, as
   from_pretrained builds the model before loading weights into it. The resident set after
   ``import torch, vggt`` is printed too (the interpreter's share of the peak). Loading a
   checkpoint into the built model is not measured here (it needs the 5 GB weights file).

2. The aggregator's returned token list: the bytes of the tensors in the list the aggregator
   returns (every layer in vggt before May 2026; layers 4, 11, 17 and 23 with None elsewhere from
   May 2026), in bf16, eval mode, no grad. A 16-frame window at 518 px through a 1B-parameter
   model is minutes on a 2-core CPU, so by default the window is 2 frames at 112 px and the
   figure is scaled to 16 frames at 518 px: the list holds, per kept layer, one (B, S, 5 + P, 2C)
   tensor, so its size is kept layers x S x (5 + (side / 14)^2) x 2C x 2 bytes, and the script
   checks that the measured size equals that product before scaling it. ``--frames 16 --side 518``
   measures the full window directly (``--device cuda`` where a GPU is available).

    python benchmarks/vggt_memory.py [--frames 2] [--side 112] [--threads 1] [--device cpu]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

FLAGS = ("enable_camera", "enable_point", "enable_depth", "enable_track")
WINDOW, SIDE, PATCH, SPECIAL = 16, 518, 14, 5  # the paper's window; VGGT's resolution and layout


def status_kib(field: str) -> int:
    """VmRSS / VmHWM of this process in KiB, from /proc/self/status."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def vggt_description() -> dict:
    import inspect
    from vggt.models.aggregator import Aggregator
    from vggt.models.vggt import VGGT
    import importlib.metadata as md
    init = inspect.signature(VGGT.__init__).parameters
    agg = inspect.signature(Aggregator.__init__).parameters
    return {"vggt": md.version("vggt"), "location": os.path.dirname(inspect.getfile(VGGT)),
            "head_flags": all(f in init for f in FLAGS), "cached_layer_indices":
            list(agg["cached_layer_indices"].default) if "cached_layer_indices" in agg else None}


def child_build(heads: bool) -> dict:
    from vggt.models.vggt import VGGT
    out = vggt_description()
    out["rss_after_imports_mib"] = status_kib("VmRSS") / 1024
    kwargs = {} if heads else {f: False for f in FLAGS}
    t0 = time.perf_counter()
    try:
        model = VGGT(**kwargs)
    except TypeError as err:
        out["error"] = f"TypeError: {err}"
        return out
    out["build_s"] = time.perf_counter() - t0
    out["peak_rss_mib"] = status_kib("VmHWM") / 1024
    out["params_m"] = sum(p.numel() for p in model.parameters()) / 1e6
    out["params_by_part_m"] = {name: sum(p.numel() for p in part.parameters()) / 1e6
                               for name, part in model.named_children()}
    out["dtype"] = str(next(model.parameters()).dtype)
    return out


def child_tokens(frames: int, side: int, device: str) -> dict:
    import torch
    from vggt.models.aggregator import Aggregator
    out = vggt_description()
    torch.manual_seed(0)
    agg = Aggregator(img_size=SIDE, patch_size=PATCH, embed_dim=1024)  # VGGT-1B's, as VGGT() builds it
    agg = agg.to(device=device, dtype=torch.bfloat16).eval()
    images = torch.rand(1, frames, 3, side, side, device=device, dtype=torch.bfloat16)
    t0 = time.perf_counter()
    with torch.no_grad():
        result = agg(images)
    out["forward_s"] = time.perf_counter() - t0
    layers = result[0]
    kept = [i for i, t in enumerate(layers) if t is not None]
    out["layers_returned"], out["layers_kept"] = len(layers), kept
    out["shape_per_layer"] = list(layers[kept[-1]].shape)
    out["dtype"] = str(layers[kept[-1]].dtype)
    measured = sum(t.numel() * t.element_size() for t in layers if t is not None)
    per_frame = SPECIAL + (side // PATCH) ** 2
    width = layers[kept[-1]].shape[-1]
    predicted = len(kept) * frames * per_frame * width * 2
    if measured != predicted:
        raise RuntimeError(f"measured {measured} B != kept layers x frames x tokens x width x 2 = {predicted} B")
    out["measured_window"] = {"frames": frames, "side": side, "tokens_per_frame": per_frame, "bytes": measured}
    full = len(kept) * WINDOW * (SPECIAL + (SIDE // PATCH) ** 2) * width * 2
    out["window_16_at_518"] = {"bytes": full, "gb": full / 1e9, "gib": full / 2 ** 30,
                               "scaled": (frames, side) != (WINDOW, SIDE)}
    return out


def run_child(args: list[str], threads: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, env=env)
    if proc.returncode:
        return {"error": f"exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import cli_checks
    cli_checks.command(measure)(argv)


def measure(argv=None) -> None:
    import cli_checks
    ap = cli_checks.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=cli_checks.int_range(1, 64), default=2,
                    help="window measured for the token list (default 2)")
    ap.add_argument("--side", type=cli_checks.int_range(PATCH, 2048), default=112,
                    help="frame side in px, a multiple of 14 (default 112)")
    ap.add_argument("--threads", type=cli_checks.int_range(1), default=1, help="torch threads per subprocess (default 1)")
    ap.add_argument("--device", default="cpu", help="device of the token-list forward pass (default cpu)")
    ap.add_argument("--child", choices=("build", "tokens"), help=argparse.SUPPRESS)
    ap.add_argument("--heads", choices=("on", "off"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.side % PATCH:
        ap.error(f"--side={a.side}; accepted: a multiple of {PATCH}")
    if a.child == "build":
        import torch
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        print(json.dumps(child_build(a.heads == "on")))
        return
    if a.child == "tokens":
        import torch
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        print(json.dumps(child_tokens(a.frames, a.side, a.device)))
        return

    rows = {"plain VGGT()": run_child(["--child", "build", "--heads", "on"], a.threads),
            "VGGT(enable_*=False)": run_child(["--child", "build", "--heads", "off"], a.threads)}
    desc = next((r for r in rows.values() if "vggt" in r), {})
    print(f"vggt {desc.get('vggt')} at {desc.get('location')}: head flags "
          f"{'accepted' if desc.get('head_flags') else 'not accepted'}, aggregator keeps "
          f"{'layers ' + str(desc['cached_layer_indices']) + ' and the last' if desc.get('cached_layer_indices') else 'every layer'}")
    print("\nBuilding VGGT-1B's shape, random fp32 weights (each in a fresh subprocess):")
    for name, r in rows.items():
        if "peak_rss_mib" not in r:
            print(f"  {name:22s} {r.get('error')}")
            continue
        parts = ", ".join(f"{k} {v:.0f} M" for k, v in r["params_by_part_m"].items() if v)
        print(f"  {name:22s} peak RSS {r['peak_rss_mib'] / 1024:.2f} GiB ({r['rss_after_imports_mib'] / 1024:.2f} GiB "
              f"after imports), {r['params_m']:.0f} M parameters ({parts}), {r['build_s']:.1f} s")
    t = run_child(["--child", "tokens", "--frames", str(a.frames), "--side", str(a.side), "--device", a.device],
                  a.threads)
    print("\nThe aggregator's returned token list, bf16:")
    if "window_16_at_518" not in t:
        print(f"  {t.get('error')}")
    else:
        m, w = t["measured_window"], t["window_16_at_518"]
        print(f"  measured: {m['frames']} frames at {m['side']} px ({m['tokens_per_frame']} tokens per frame): "
              f"{len(t['layers_kept'])} of {t['layers_returned']} layers kept {t['layers_kept']}, "
              f"{m['bytes'] / 2 ** 20:.2f} MiB ({t['forward_s']:.1f} s forward)")
        print(f"  16 frames at 518 px{' (scaled from the measured window)' if w['scaled'] else ''}: "
              f"{w['gb']:.2f} GB ({w['gib']:.2f} GiB)")
    print("\n" + json.dumps({"build": rows, "tokens": t}))


if __name__ == "__main__":
    main()
