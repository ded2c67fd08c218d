"""Ways to run the network faster on a CPU, side by side: latency per pair and accuracy.

    ONEDNN_MAX_CPU_ISA=AVX2 python tools/network_options.py ROOT [--options eager int8 ...]
        [--native] [--threads 2] [--json]

Every option (``OPTIONS``) gets two registrars built from the same ``RegistrarConfig``
(float32 MLPs, ``--threads``): the default refinement (the network, then GICP) and the
network alone (``refinement none``). The scans of pairs ``(i, i + gap)`` of ROOT's sequence
are visited once, newest first, and each option in turn (A B C A B C ..., so that a neighbour's
load hits all alike) computes the scan's pyramid and registers it as the source into the
cached pyramid of scan ``i + gap``, as the online network worker does. The latency of a pair
is the source's pyramid (``Registrar.extract_pyramid``) plus the match (``match_ms`` of
``Registrar.network_registration``; retries are counted, not timed), on the default path;
accuracy is RTE / RRE / recall on both paths, and on the shared real pair as given and moved
30 deg, 8 m. ``--native`` adds the default (``eager``) in a child process without
``ONEDNN_MAX_CPU_ISA``, driven in the same interleaved loop.

The MLPs are the 1x1 convolutions, applied as matrix products on channels-last features
(``network.pointwise``); ``mlp_runs`` replaces each run of folded convolutions and ReLUs
by one module that a backend computes, except the two first convolutions whose weights are
read block by block (the descriptor's ``mlp1`` and the matchers' ``convs_1``). Sampling
(FPS), kNN (KD-tree), attention and the Kabsch solves stay in PyTorch. Prints a table;
``--json`` prints only JSON on stdout (progress on stderr).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OPTIONS = {
    "eager": "PyTorch eager, float32 (today's CPU default with float32 precision)",
    "eager-seed1": "the same with another input sample (seed 1): the noise of the input",
    "compile": "torch.compile (inductor, freezing) of each detector, descriptor extractor "
               "and matcher module and of the neighbour-aware descriptor; FPS (numba) and "
               "kNN (scipy) are graph breaks",
    "onnxruntime": "the MLP runs exported to ONNX (torch.onnx), run by ONNX Runtime",
    "openvino": "the same ONNX MLP runs, compiled by OpenVINO (CPU, f32)",
    "int8": "the MLP runs as int8 dynamic quantisation (quantize_dynamic of nn.Linear, "
            "oneDNN engine)",
    "points-12288": "12288 input points instead of 16384",
    "points-8192": "8192 input points",
    "neighbours-half": "half the detectors' neighbours (k 32/16/8 instead of 64/32/16)",
}
PACKAGES = {"onnxruntime": ("onnxruntime", "onnx"), "openvino": ("openvino", "onnx")}
PATHS = ("gicp", "none")
REAL_CASES = ("as given", "moved 30 deg, 8 m")


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def missing_package(option: str) -> str | None:
    """Why ``option`` cannot run here (a package it needs is not installed), or None."""
    import importlib.util

    for package in PACKAGES.get(option, ()):
        if importlib.util.find_spec(package) is None:
            return f"needs the '{package}' package (pip install {package}), not installed"
    return None


# --- the MLP runs and their backends ---------------------------------------------------------

def mlp_runs(model, make_run) -> int:
    """Replace each run of folded 1x1 convolutions and ReLUs in ``model``'s stacks by
    ``make_run(ops)`` (ops: ``("linear", weight [O, I], bias [O])`` or ``("relu",)``) at the
    run's first index, Identity after it (slices such as ``convs_1[1:]`` keep their meaning).
    Returns how many runs were replaced."""
    from torch import nn

    from hregnet_core.network import DescriptorExtractor, _Matcher

    read_first = {id(m.mlp1) for m in model.modules() if isinstance(m, DescriptorExtractor)}
    read_first |= {id(m.convs_1) for m in model.modules() if isinstance(m, _Matcher)}
    stacks = [m for m in model.modules() if isinstance(m, nn.Sequential)
              and all(isinstance(x, (nn.Conv1d, nn.Conv2d, nn.ReLU, nn.Identity)) for x in m)]
    replaced = 0
    for stack in stacks:
        start = 1 if id(stack) in read_first else 0
        ops = []
        for layer in list(stack)[start:]:
            if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
                if layer.bias is None:
                    raise ValueError("mlp_runs needs folded BatchNorms (fuse)")
                ops.append(("linear", layer.weight.detach().flatten(1), layer.bias.detach()))
            elif isinstance(layer, nn.ReLU):
                ops.append(("relu",))
        if not any(op[0] == "linear" for op in ops):
            continue
        stack[start] = make_run(ops)
        for i in range(start + 1, len(stack)):
            stack[i] = nn.Identity()
        replaced += 1
    return replaced


def torch_chain(ops):
    """The ops of a run as ``nn.Sequential`` of ``nn.Linear`` and ``nn.ReLU`` on ``[R, C]``."""
    import torch
    from torch import nn

    layers = []
    for op in ops:
        if op[0] == "relu":
            layers.append(nn.ReLU())
            continue
        linear = nn.Linear(op[1].shape[1], op[1].shape[0])
        with torch.no_grad():
            linear.weight.copy_(op[1])
            linear.bias.copy_(op[2])
        layers.append(linear)
    return nn.Sequential(*layers).eval()


def flat_run(compute, out_channels: int):
    """A module computing ``compute(rows [R, C]) -> [R, O]`` on ``[..., C]`` features."""
    from torch import nn

    class FlatRun(nn.Module):
        def forward(self, x):
            lead = x.shape[:-1]
            return compute(x.reshape(-1, x.shape[-1]).contiguous()).view(*lead, out_channels)

    return FlatRun()


def out_channels(ops) -> int:
    return [op for op in ops if op[0] == "linear"][-1][1].shape[0]


def export_onnx(ops, folder: Path, index: int) -> Path:
    """The run exported by ``torch.onnx.export`` with a dynamic row count."""
    import torch

    chain = torch_chain(ops)
    path = folder / f"run_{index}.onnx"
    example = torch.zeros(16, ops[[o[0] for o in ops].index("linear")][1].shape[1])
    with torch.inference_mode(False), torch.no_grad():
        torch.onnx.export(chain, (example,), str(path), input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "rows"}, "y": {0: "rows"}}, dynamo=False)
    return path


def onnxruntime_run(threads: int, folder: Path):
    import onnxruntime as ort
    import torch

    counter = [0]

    def make(ops):
        path = export_onnx(ops, folder, counter[0])
        counter[0] += 1
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        runtime = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return flat_run(lambda rows: torch.from_numpy(
            runtime.run(None, {"x": rows.numpy()})[0]), out_channels(ops))

    return make


def openvino_run(threads: int, folder: Path):
    import openvino as ov
    import torch

    core, counter = ov.Core(), [0]
    config = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32",
              "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1, "ENABLE_CPU_PINNING": False}

    def make(ops):
        path = export_onnx(ops, folder, counter[0])
        counter[0] += 1
        requests = {}  # row count -> infer request of the model compiled for that shape

        def compute(rows):
            if rows.shape[0] not in requests:
                model = core.read_model(str(path))
                model.reshape({0: list(rows.shape)})
                requests[rows.shape[0]] = core.compile_model(model, "CPU",
                                                             config).create_infer_request()
            request = requests[rows.shape[0]]
            request.infer({0: rows.numpy()})
            return torch.from_numpy(request.get_output_tensor(0).data.copy())

        return flat_run(compute, out_channels(ops))

    return make


def int8_run():
    import torch

    torch.backends.quantized.engine = "onednn"  # the engine that ONEDNN_MAX_CPU_ISA caps

    def make(ops):
        chain = torch.ao.quantization.quantize_dynamic(torch_chain(ops), {torch.nn.Linear},
                                                       dtype=torch.qint8)
        return flat_run(chain, out_channels(ops))

    return make


def compile_modules(model) -> list[str]:
    """Compile the network's modules in place (see ``OPTIONS["compile"]``); their names."""
    import torch
    import torch._dynamo
    import torch._inductor.config

    from hregnet_core import network

    # FPS (numba) and kNN (scipy) stay eager: Dynamo fails to guard the tensors they make
    # from numpy under inference mode, so it must not trace into them
    for name in ("farthest_point_sample", "knn"):
        setattr(network, name, torch.compiler.disable(getattr(network, name)))
    torch._inductor.config.freezing = True
    torch._dynamo.config.cache_size_limit = 64
    names = []
    features = model.feature_extraction
    for layer in network.LAYERS:
        for part in ("detector", "desc_extractor"):
            name = f"{part}_{layer}"
            setattr(features, name, torch.compile(getattr(features, name), dynamic=False))
            names.append(f"feature_extraction.{name}")
    coarse = model.coarse_corres
    coarse.neighbour_aware = torch.compile(coarse.neighbour_aware, dynamic=False)
    names.append("coarse_corres.neighbour_aware")
    for name in ("coarse_corres", "fine_corres_2", "fine_corres_1"):
        setattr(model, name, torch.compile(getattr(model, name), dynamic=False))
        names.append(name)
    return names


# --- one option's registrars -----------------------------------------------------------------

class OptionRun:
    """One option's registrar per path (``PATHS``) and the pyramids that later pairs read."""

    def __init__(self, option: str, threads: int, paths=PATHS, workdir: Path | None = None):
        from hregnet_core.network import LAYERS
        from hregnet_core.registrar import Registrar

        start = time.perf_counter()
        self.option, self.paths, self.notes = option, paths, ""
        settings = {"device": "cpu", "threads": threads, "precision": "float32"}
        if option.startswith("points-"):
            settings["num_points"] = int(option.split("-")[1])
        if option == "eager-seed1":
            settings["seed"] = 1
        self.registrars = {path: Registrar(refinement=path, **settings) for path in paths}
        for path, registrar in self.registrars.items():
            model = registrar.model
            if option == "neighbours-half":
                for layer in LAYERS:
                    detector = getattr(model.feature_extraction, f"detector_{layer}")
                    detector.k //= 2
            elif option == "compile":
                self.notes = "compiled: " + ", ".join(compile_modules(model))
            elif option in ("onnxruntime", "openvino", "int8"):
                folder = Path(tempfile.mkdtemp(dir=workdir, prefix=f"{option}-{path}-"))
                make = {"onnxruntime": lambda f=folder: onnxruntime_run(threads, f),
                        "openvino": lambda f=folder: openvino_run(threads, f),
                        "int8": int8_run}[option]()
                runs = mlp_runs(model, make)
                self.notes = (f"{runs} MLP runs per network (every folded 1x1 conv but the "
                              f"descriptor mlp1's and the matchers' first)")
            registrar.warm_up()
        self.setup_s = time.perf_counter() - start
        self.features: dict[str, dict[int, object]] = {path: {} for path in paths}

    def _features(self, path: str, points):
        """A scan's features on ``path`` and the ms its pyramid took."""
        registrar = self.registrars[path]
        if path == "gicp":
            features = registrar.extract_front(points)
            start = time.perf_counter()
            registrar.extract_pyramid(features)
            return features, (time.perf_counter() - start) * 1e3
        features = registrar.extract(registrar.preprocess(points), preprocess=False)
        return features, features.extract_ms

    def _register(self, path: str, source, target) -> dict:
        registrar = self.registrars[path]
        timings: dict[str, float] = {}
        result = registrar.network_registration(source, target, timings)
        transform = result.transform
        if path == "gicp":
            transform = registrar.best_refined(source, target,
                                               {"network": result.layers[-1]})[0].transform
        return {"transform": np.asarray(transform).tolist(), "match_ms": timings["match_ms"],
                "retries": result.retries}

    def step(self, index: int, points, target: int | None) -> dict:
        """Scan ``index``'s pyramid on every path and, with ``target``, its registration
        into that (earlier visited) scan; forgets the pyramids no later source reads."""
        out = {}
        for path in self.paths:
            cache = self.features[path]
            cache[index], extract_ms = self._features(path, points)
            out[path] = {"extract_ms": extract_ms}
            if target is not None:
                out[path].update(self._register(path, cache[index], cache[target]))
                for old in [k for k in cache if k >= target]:
                    del cache[old]
        return out

    def real_pair(self, source, target) -> dict:
        """The registration of one pair of raw scans on every path."""
        out = {}
        for path in self.paths:
            src, _ = self._features(path, source)
            dst, _ = self._features(path, target)
            out[path] = self._register(path, src, dst)
        return out


class ChildRun:
    """An ``OptionRun`` in a child process with its own environment (``--native``)."""

    def __init__(self, option: str, argv: list[str], env: dict):
        self.option, self.notes = option, "separate process, ONEDNN_MAX_CPU_ISA unset"
        self.paths = ("gicp",)
        self.process = subprocess.Popen([sys.executable, __file__, *argv, "--worker", option],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                        text=True)
        self.setup_s = self._ask({"ready": True})["setup_s"]

    def _ask(self, request: dict) -> dict:
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the {self.option} child process ended")
        return json.loads(line)

    def step(self, index: int, points, target: int | None) -> dict:
        """``OptionRun.step`` in the child (which reads the scan itself)."""
        return self._ask({"index": index, "target": target})

    def close(self) -> None:
        """End the child (it ends when its stdin closes)."""
        self.process.stdin.close()
        self.process.wait(30)


def serve(args, sequence) -> int:
    """The child's loop: one JSON request a line on stdin, one JSON answer on stdout."""
    run = OptionRun(args.worker, args.threads, ("gicp",))
    for line in sys.stdin:
        request = json.loads(line)
        if request.get("ready"):
            answer = {"setup_s": run.setup_s}
        else:
            answer = run.step(request["index"], sequence.scan(request["index"]),
                              request["target"])
        print(json.dumps(answer), flush=True)
    return 0


# --- the comparison --------------------------------------------------------------------------

def summary(errors: list[tuple[float, float]], reference=None) -> dict:
    """Recall and RTE / RRE of ``errors`` [(rte_m, rre_deg)]; with ``reference`` (eager's,
    the same pairs), the mean differences and how many pairs changed success."""
    from hregnet_core.metrics import registered, registration_summary

    rte, rre = np.array(errors, float).reshape(-1, 2).T
    out = registration_summary(rte, rre)
    if reference is not None:
        ref_rte, ref_rre = np.array(reference, float).reshape(-1, 2).T
        out.update({"rte_diff_mean_m": float(np.mean(rte - ref_rte)),
                    "rte_absdiff_median_m": float(np.median(np.abs(rte - ref_rte))),
                    "rre_absdiff_median_deg": float(np.median(np.abs(rre - ref_rre))),
                    "success_flips": int(np.sum(registered(rte, rre)
                                                != registered(ref_rte, ref_rre)))})
    return out


def latency(pairs: list[dict], warmup: int) -> dict:
    """p50 / p95 of the network's time per pair (pyramid + match) after ``warmup`` pairs."""
    timed = pairs[warmup:]
    total = [p["extract_ms"] + p["match_ms"] for p in timed]
    pct = lambda v, q: float(np.percentile(v, q)) if v else None  # noqa: E731
    return {"pairs_timed": len(timed), "p50_ms": pct(total, 50), "p95_ms": pct(total, 95),
            "extract_p50_ms": pct([p["extract_ms"] for p in timed], 50),
            "match_p50_ms": pct([p["match_ms"] for p in timed], 50),
            "retried_pairs": sum(p["retries"] > 0 for p in pairs)}


def compare(args, sequence) -> dict:
    from hregnet_core.commands.bench import cpu_flags
    from hregnet_core.config import shared_folder
    from hregnet_core.kitti import gap_pairs
    from hregnet_core.metrics import rte_rre

    pairs = [(i, j, t) for i, j, t in gap_pairs(sequence.poses_lidar, args.gap)
             if i % args.stride == 0][:args.limit]
    truth = {i: t for i, _, t in pairs}
    sources = {j: i for i, j, _ in pairs}  # target -> source, to visit newest first
    visit = sorted({i for i, _, _ in pairs} | set(sources), reverse=True)
    skipped, runs = {}, []
    for option in args.options:
        reason = missing_package(option)
        if reason:
            skipped[option] = reason
            log(f"{option}: skipped, {reason}")
            continue
        log(f"{option}: building")
        runs.append(OptionRun(option, args.threads, workdir=Path(args.workdir)))
    if args.native:
        env = {k: v for k, v in os.environ.items() if k != "ONEDNN_MAX_CPU_ISA"}
        log("eager, unrestricted ISA: building in a child process")
        runs.append(ChildRun("eager", child_argv(args), env))
    names = [run.option if not isinstance(run, ChildRun) else "eager (native ISA)"
             for run in runs]
    results = {name: {path: [] for path in run.paths} for name, run in zip(names, runs)}
    target_of = {i: j for i, j, _ in pairs}
    for n, index in enumerate(visit):
        points = sequence.scan(index)
        for name, run in zip(names, runs):
            step = run.step(index, points, target_of.get(index))
            for path, out in step.items():
                if "transform" in out:
                    rte, rre = rte_rre(np.array(out["transform"]), truth[index])
                    results[name][path].append({**out, "rte_m": float(rte),
                                                "rre_deg": float(rre), "pair": index})
        log(f"scan {index} ({n + 1}/{len(visit)})")
    real = {}
    if not args.no_real:
        from hregnet_core.training.card import large_motion, moved_by, real_pair

        source, target, reference = real_pair(shared_folder())
        motion = large_motion()
        cases = {REAL_CASES[0]: (target, reference),
                 REAL_CASES[1]: (moved_by(motion, target).astype(np.float32),
                                 motion @ reference)}
        for name, run in zip(names, runs):
            if isinstance(run, ChildRun):
                continue
            real[name] = {path: {} for path in run.paths}
            for case, (tgt, expected) in cases.items():
                for path, out in run.real_pair(source, tgt).items():
                    rte, rre = rte_rre(np.array(out["transform"]), expected)
                    real[name][path][case] = {"rte_m": float(rte), "rre_deg": float(rre)}
        log("real pair done")
    for run in runs:
        if isinstance(run, ChildRun):
            run.close()
    rows = []
    reference = {path: [(p["rte_m"], p["rre_deg"]) for p in results["eager"][path]]
                 for path in PATHS} if "eager" in results else {}
    for name, run in zip(names, runs):
        row = {"option": name, "what": OPTIONS[run.option], "notes": run.notes,
               "setup_s": run.setup_s, **latency(results[name]["gicp"], args.warmup)}
        for path in run.paths:
            errors = [(p["rte_m"], p["rre_deg"]) for p in results[name][path]]
            row[f"validation_{path}"] = summary(errors, reference.get(path)
                                                if name != "eager" else None)
            if path == "none":
                row["retried_pairs_none"] = sum(p["retries"] > 0 for p in results[name][path])
        row["real_pair"] = real.get(name, {})
        eager = next((r for r in rows if r["option"] == "eager"), None)
        timed = eager is None or None not in (row["p50_ms"], eager["p50_ms"])
        # None: no pair was timed (every pair went to the warm-up)
        row["p50_vs_eager"] = (None if not timed else
                               row["p50_ms"] / eager["p50_ms"] if eager else 1.0)
        rows.append(row)
    return {"cpu_flags": cpu_flags(), "threads": args.threads,
            "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA"),
            "root": str(args.root), "sequence": args.sequence, "gap": args.gap,
            "stride": args.stride, "pairs": len(pairs), "warmup_pairs": args.warmup,
            "rows": rows, "skipped": skipped}


def child_argv(args) -> list[str]:
    return [str(args.root), "--sequence", args.sequence, "--threads", str(args.threads)]


def print_table(report: dict) -> None:
    def f(value, digits=2):
        return "-" if value is None else f"{value:.{digits}f}"

    def acc(s):
        return (f"{s['successful']}/{s['pairs']} {f(s['rte_mean_m'], 3)} "
                f"{f(s['rre_mean_deg'], 3)}") if s else "-"

    def real(r, path):
        cases = r.get(path, {})
        return " / ".join(f"{f(cases[c]['rte_m'], 3)} {f(cases[c]['rre_deg'], 2)}"
                          for c in REAL_CASES if c in cases) or "-"

    print(f"CPU flags: {report['cpu_flags']}; threads {report['threads']}; "
          f"{report['pairs']} pairs (gap {report['gap']}, every {report['stride']}), "
          f"{report['rows'][0]['pairs_timed'] if report['rows'] else 0} timed")
    print("| option | p50 ms | p95 ms | vs eager | extract p50 | match p50 | "
          "network+GICP: ok, RTE m, RRE deg | network alone: ok, RTE m, RRE deg | "
          "real pair GICP (given / moved) | real pair alone (given / moved) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in report["rows"]:
        print(f"| {r['option']} | {f(r['p50_ms'], 0)} | {f(r['p95_ms'], 0)} | "
              f"{f(r['p50_vs_eager'])} | {f(r['extract_p50_ms'], 0)} | "
              f"{f(r['match_p50_ms'], 0)} | {acc(r.get('validation_gicp'))} | "
              f"{acc(r.get('validation_none'))} | {real(r['real_pair'], 'gicp')} | "
              f"{real(r['real_pair'], 'none')} |")
    for option, reason in report["skipped"].items():
        print(f"skipped {option}: {reason}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="KITTI-format root (hregnet simulate writes one)")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--options", nargs="+", default=list(OPTIONS), choices=list(OPTIONS))
    parser.add_argument("--gap", type=int, default=10, help="pairs (i, i + gap); default 10")
    parser.add_argument("--stride", type=int, default=1, help="every stride-th source i")
    parser.add_argument("--limit", type=int, default=None, help="at most this many pairs")
    parser.add_argument("--warmup", type=int, default=2, help="first pairs not timed")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--native", action="store_true",
                        help="also eager without ONEDNN_MAX_CPU_ISA, in a child process")
    parser.add_argument("--no-real", action="store_true", help="skip the shared real pair")
    parser.add_argument("--workdir", default=tempfile.gettempdir(),
                        help="where the exported ONNX files go")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    args = parser.parse_args(argv)
    from hregnet_core.kitti import KittiSequence

    sequence = KittiSequence(args.root, args.sequence)
    if args.worker:
        return serve(args, sequence)
    report = compare(args, sequence)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print_table(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
