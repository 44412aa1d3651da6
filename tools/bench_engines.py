"""Benchmark (not a test): the network's encoder on several inference engines, side by side.

Usage:
    python tools/bench_engines.py [--scans 6] [--rounds 3] [--threads 1 2]
        [--engines eager,eager-nograd,eager-dense,compile,onnxruntime,openvino]
        [--compile-modes default max-autotune-no-cudagraphs] [--png docs/engines.png]

The learned part of an encode (:meth:`ReLaTo.embed` given the scan's parameter-free
:class:`Structure`) runs on each engine: eager PyTorch as the runtime does today (packed sparse
neighbourhoods, ``inference_mode``; also under ``no_grad``, and with every slot computed, the
dense path), ``torch.compile`` of the dense path, and the dense path exported to ONNX and run by
ONNX Runtime and OpenVINO (an exported graph cannot hold the packed path: its edge count is data
dependent). The structure (FPS, ball queries) and the match (top-K, SVD, data-dependent power
iterations) stay in eager PyTorch: the SVD and the early-exit loops do not export.

Checks, on real KITTI scans (``../shared/data``): each engine's level and decoder features
against eager's, and the coarse / refined transforms of consecutive pairs when eager's match
runs on that engine's encodings (max abs diff; the bar is 1e-4). Times: one encode per scan
per engine, engines interleaved scan by scan in one process (the order rotated each round),
``--rounds`` rounds, per thread count; prints median / p95 ms and the median of the per-scan
ratios to eager (same scan, same round), and writes a PNG of those ratios.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import relato_core.model.attention as attention  # noqa: E402
from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.model.compiled import dense_embed, levels_of  # noqa: E402
from relato_core.model.encoder import take  # noqa: E402
from relato_core.model.inference import NetworkEstimator  # noqa: E402
from relato_core.model.network import Encoded, ReLaTo, Structure  # noqa: E402
from relato_core.preprocess import preprocess  # noqa: E402

DATA = ROOT.parent / 'shared' / 'data'
SETS = {
    'kitti 00': DATA / 'kitti_odometry_00' / 'sequences' / '00' / 'velodyne',
    'raw drive': DATA / 'kitti_raw_drive_22frames' / 'velodyne',
}
ALL = 'eager,eager-nograd,eager-dense,compile,onnxruntime,openvino'


def embed_dense(
    net: ReLaTo, xy: torch.Tensor, st: Structure
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """:func:`relato_core.model.compiled.dense_embed` (what ``model.engine: compile`` compiles)
    of a :class:`Structure`."""
    return dense_embed(net, xy, st.hoods, st.sels, st.interp)


def flat_inputs(xy: torch.Tensor, st: Structure) -> list[torch.Tensor]:
    """The graph's inputs: ``xy``, every hood's ``idx, mask``, every FPS ``sel``, every
    interpolation's ``idx, w`` (all batch 1)."""
    out = [xy]
    for idx, mask in st.hoods:
        out += [idx, mask]
    out += list(st.sels)
    for idx, w in st.interp:
        out += [idx, w]
    return out


class DenseGraph(torch.nn.Module):
    """:func:`embed_dense` over :func:`flat_inputs` (what is exported / compiled)."""

    def __init__(self, net: ReLaTo) -> None:
        super().__init__()
        self.net = net
        self.n_hoods = len(net.encoder.blocks) + 1

    def forward(self, *flat: torch.Tensor) -> tuple[torch.Tensor, ...]:
        h, s = self.n_hoods, self.n_hoods - 1
        xy = flat[0]
        hoods = [(flat[1 + 2 * i], flat[2 + 2 * i]) for i in range(h)]
        sels = list(flat[1 + 2 * h : 1 + 2 * h + s])
        rest = flat[1 + 2 * h + s :]
        interp = [(rest[2 * i], rest[2 * i + 1]) for i in range(len(rest) // 2)]
        feats, dec = embed_dense(self.net, xy, Structure(None, hoods, sels, interp))
        return (*feats, dec)


def assemble(net: ReLaTo, points: torch.Tensor, st: Structure, engine: Callable) -> Encoded:
    """:meth:`ReLaTo.encode` with the learned part run by ``engine(flat inputs) -> outputs``."""
    xy, centre = net._frame(points)
    xy = take(xy, st.perm)
    outs = engine(flat_inputs(xy, st))
    return Encoded(xy, centre, levels_of(xy, st.sels, list(outs[:-1])), outs[-1])


def export_onnx(net: ReLaTo, example: list[torch.Tensor], path: Path) -> str:
    """Exports :class:`DenseGraph` (static shapes); returns which exporter worked."""
    graph = DenseGraph(net).eval()
    names = [f'in{i}' for i in range(len(example))]
    with torch.no_grad():
        try:
            torch.onnx.export(
                graph, tuple(example), str(path), input_names=names, dynamo=True, verbose=False
            )
            return 'dynamo'
        except Exception as err:  # noqa: BLE001 - report and fall back to the tracer
            print(f'  dynamo ONNX export failed ({type(err).__name__}: {err}); tracing instead')
            torch.onnx.export(graph, tuple(example), str(path), input_names=names, dynamo=False)
            return 'torchscript'


def ort_engine(path: Path, threads: int) -> Callable:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # no spin-waiting after a run: on a shared 2-core host it steals the next engine's core
    opts.add_session_config_entry('session.intra_op.allow_spinning', '0')
    sess = ort.InferenceSession(str(path), opts, providers=['CPUExecutionProvider'])
    names = [i.name for i in sess.get_inputs()]

    def run(flat: list[torch.Tensor]) -> list[torch.Tensor]:
        outs = sess.run(None, {n: t.numpy() for n, t in zip(names, flat, strict=True)})
        return [torch.from_numpy(o) for o in outs]

    return run


def ov_engine(path: Path, threads: int) -> Callable:
    import openvino as ov

    core = ov.Core()
    model = core.read_model(str(path))
    compiled = core.compile_model(
        model,
        'CPU',
        {
            'INFERENCE_NUM_THREADS': threads,
            'PERFORMANCE_HINT': 'LATENCY',
            'INFERENCE_PRECISION_HINT': 'f32',
        },
    )
    request = compiled.create_infer_request()

    def run(flat: list[torch.Tensor]) -> list[torch.Tensor]:
        res = request.infer([t.numpy() for t in flat])
        return [torch.from_numpy(np.array(res[o])) for o in compiled.outputs]

    return run


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scans', type=int, default=6, help='scans per data set')
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--threads', type=int, nargs='+', default=[1, 2])
    parser.add_argument('--engines', default=ALL)
    parser.add_argument('--compile-modes', nargs='*', default=['default'])
    parser.add_argument('--png', default=str(ROOT / 'docs' / 'engines.png'))
    args = parser.parse_args()
    wanted = args.engines.split(',')

    est = NetworkEstimator(RelatoConfig())
    net = est.net
    pre = est.cfg.preprocess
    clouds, names = [], []
    for name, folder in SETS.items():
        files = sorted(folder.glob('*.bin'))[: args.scans]
        for f in files:
            x = np.fromfile(f, np.float32).reshape(-1, 4)
            clouds.append(torch.from_numpy(preprocess(x, pre, pre.seed).net_points)[None])
            names.append(name)
    with torch.inference_mode():
        structs = [net.structure(p) for p in clouds]

    def eager(grad_mode: Callable, pack: float) -> Callable:
        def run(p: torch.Tensor, st: Structure) -> Encoded:
            attention.PACK_BELOW = pack
            try:
                with grad_mode():
                    return net.encode(p, st)
            finally:
                attention.PACK_BELOW = 0.8

        return run

    # engine name -> threads -> encode(points, structure)
    engines: dict[str, dict[int, Callable]] = {}
    base = {t: eager(torch.inference_mode, 0.8) for t in args.threads}
    engines['eager'] = base
    if 'eager-nograd' in wanted:
        engines['eager-nograd'] = {t: eager(torch.no_grad, 0.8) for t in args.threads}
    if 'eager-dense' in wanted:
        engines['eager-dense'] = {t: eager(torch.inference_mode, 0.0) for t in args.threads}
    setup: dict[str, float] = {}
    if 'compile' in wanted:
        for mode in args.compile_modes:
            graph = DenseGraph(net).eval()
            fn = torch.compile(graph, mode=mode, dynamic=False)
            t0 = time.perf_counter()
            try:
                with torch.inference_mode():
                    for p, st in zip(clouds[:2], structs[:2], strict=True):
                        assemble(net, p, st, lambda f, fn=fn: fn(*f))
            except Exception as err:  # noqa: BLE001 - an engine that fails is reported
                print(f'torch.compile mode={mode}: failed ({type(err).__name__}: {err})')
                continue
            setup[f'compile:{mode}'] = time.perf_counter() - t0

            def run(p, st, fn=fn):
                with torch.inference_mode():
                    return assemble(net, p, st, lambda f: fn(*f))

            engines[f'compile:{mode}'] = {t: run for t in args.threads}
    tmp = Path(tempfile.mkdtemp(prefix='relato_engines_'))
    onnx_path = tmp / 'embed.onnx'
    if 'onnxruntime' in wanted or 'openvino' in wanted:
        xy = take(net._frame(clouds[0])[0], structs[0].perm)
        t0 = time.perf_counter()
        how = export_onnx(net, flat_inputs(xy, structs[0]), onnx_path)
        setup['onnx export'] = time.perf_counter() - t0
        print(f'ONNX export ({how}): {onnx_path.stat().st_size / 1e3:.0f} kB')
        for name, make in (('onnxruntime', ort_engine), ('openvino', ov_engine)):
            if name not in wanted:
                continue
            per = {}
            for t in args.threads:
                t0 = time.perf_counter()
                eng = make(onnx_path, t)
                setup[f'{name} t{t}'] = time.perf_counter() - t0

                def run(p, st, eng=eng):
                    with torch.inference_mode():
                        return assemble(net, p, st, eng)

                per[t] = run
            engines[name] = per

    # accuracy: features and the pairs' transforms against eager (packed, inference_mode)
    acc: dict[str, tuple[float, float]] = {}
    with torch.inference_mode():
        ref = [base[args.threads[0]](p, st) for p, st in zip(clouds, structs, strict=True)]
        pairs = [i for i in range(len(clouds) - 1) if names[i] == names[i + 1]]
        ref_T = {i: net.match(ref[i + 1], ref[i]) for i in pairs}
        for name, per in engines.items():
            encs = [per[args.threads[0]](p, st) for p, st in zip(clouds, structs, strict=True)]
            df = 0.0
            for a, b in zip(encs, ref, strict=True):
                df = max(df, float((a.dec - b.dec).abs().max()))
                for la, lb in zip(a.levels, b.levels, strict=True):
                    df = max(df, float((la.feats - lb.feats).abs().max()))
            dT = 0.0
            for i in pairs:
                out = net.match(encs[i + 1], encs[i])
                for key in ('coarse', 'refined'):
                    dT = max(dT, float((out[key] - ref_T[i][key]).abs().max()))
            acc[name] = (df, dT)

    # timings, interleaved scan by scan, the engine order rotated each round
    order = list(engines)
    times: dict[tuple[str, int], list[float]] = {(e, t): [] for e in order for t in args.threads}
    ratios: dict[tuple[str, int], list[float]] = {k: [] for k in times}
    for t in args.threads:
        torch.set_num_threads(t)
        for p, st in zip(clouds[:2], structs[:2], strict=True):  # warm every engine
            for e in order:
                engines[e][t](p, st)
        for r in range(args.rounds):
            rot = order[r % len(order) :] + order[: r % len(order)]
            for p, st in zip(clouds, structs, strict=True):
                got = {}
                for e in rot:
                    t0 = time.perf_counter()
                    engines[e][t](p, st)
                    got[e] = 1e3 * (time.perf_counter() - t0)
                for e in order:
                    times[(e, t)].append(got[e])
                    ratios[(e, t)].append(got[e] / got['eager'])
    torch.set_num_threads(1)

    n = len(clouds)
    print(f'\n{n} scans ({", ".join(sorted(set(names)))}) x {args.rounds} rounds per threads')
    print('setup s: ' + ', '.join(f'{k} {v:.1f}' for k, v in setup.items()))
    head = f'{"engine":24s} {"thr":>3s} {"median ms":>9s} {"p95 ms":>7s} {"vs eager":>8s}'
    print(head + f' {"max |feat diff|":>15s} {"max |T diff|":>12s}')
    rows = []
    for t in args.threads:
        for e in order:
            v = np.array(times[(e, t)])
            ratio = float(np.median(ratios[(e, t)]))
            med, p95 = float(np.median(v)), float(np.percentile(v, 95))
            rows.append((e, t, med, p95, ratio, *acc[e]))
            print(
                f'{e:24s} {t:3d} {med:9.1f} {p95:7.1f} {ratio:8.2f} '
                f'{acc[e][0]:15.1e} {acc[e][1]:12.1e}'
            )
    if args.png:
        plot(rows, args.threads, Path(args.png), f'{n} KITTI scans x {args.rounds} rounds')
        print(f'wrote {args.png}')
    return 0


def plot(rows: list[tuple], threads: list[int], path: Path, title: str) -> None:
    """Bars: each engine's median encode time over eager's (same run), per thread count."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    engines = list(dict.fromkeys(r[0] for r in rows))
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / len(threads)
    for j, t in enumerate(threads):
        vals = [next(r[4] for r in rows if r[0] == e and r[1] == t) for e in engines]
        xs = np.arange(len(engines)) + (j - (len(threads) - 1) / 2) * width
        bars = ax.bar(xs, vals, width, label=f'{t} thread{"s" if t > 1 else ""}')
        for b, v in zip(bars, vals, strict=True):
            ax.text(b.get_x() + b.get_width() / 2, v, f'{v:.2f}', ha='center', va='bottom')
    ax.axhline(1.0, color='k', lw=0.8)
    labels = [e.replace('-no-cudagraphs', '') for e in engines]
    ax.set_xticks(np.arange(len(engines)), labels, rotation=15)
    ax.set_ylabel('encode time / eager (median per scan)')
    ax.set_title(f'Encoder on each inference engine, {title} (lower is faster)')
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == '__main__':
    sys.exit(main())
