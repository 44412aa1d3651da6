"""The speed paths change how the work is done, never the answer: process settings, in-place
inference, lazy covariances, encodings that cross a process boundary."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from relato_core.config import ArchitectureConfig, ModelConfig, RelatoConfig
from relato_core.model import kernels
from relato_core.model.attention import GeLatto, PackedHood
from relato_core.model.network import Encoded, ReLaTo
from relato_core.model.pooling import consistency_scores
from relato_core.registrar import Registrar
from relato_core.runtime import keep_heap, limit_blas_threads


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='glibc mallopt')
def test_the_heap_is_kept_once_and_for_all() -> None:
    assert keep_heap() and keep_heap()  # idempotent


def test_blas_is_capped_at_the_configured_threads() -> None:
    from threadpoolctl import threadpool_info

    limit_blas_threads(1)
    blas = [i for i in threadpool_info() if i['user_api'] == 'blas']
    assert blas and all(i['num_threads'] == 1 for i in blas)


@pytest.mark.parametrize(('n', 'c', 'groups'), [(300, 32, 8), (120, 48, 0)])
def test_in_place_attention_equals_the_differentiable_one(n: int, c: int, groups: int) -> None:
    torch.manual_seed(0)
    layer = GeLatto(c, c, 0.3, 16, True, groups).eval()
    points, feats = torch.randn(1, n, 3) * 0.5, torch.randn(1, n, c)
    expected = layer(points, feats)  # grad enabled: the autograd path
    with torch.inference_mode():
        got = layer(points, feats)
    assert expected.requires_grad and not got.requires_grad
    torch.testing.assert_close(got, expected.detach(), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ('batch', 'spread', 'packed'), [(1, 1.5, True), (2, 1.5, True), (1, 0.1, False)]
)
def test_a_sparse_neighbourhood_is_packed_and_gives_the_same_features(
    batch: int, spread: float, packed: bool
) -> None:
    torch.manual_seed(4)
    layer = GeLatto(32, 32, 0.3, 16, True, 8).eval()
    points, feats = torch.randn(batch, 400, 3) * spread, torch.randn(batch, 400, 32)
    expected = layer(points, feats)
    with torch.inference_mode():
        hood = layer.neighbours(points)
        got = layer(points, feats, hood)
    assert isinstance(hood, PackedHood) == packed  # few slots in the ball: only those computed
    if packed:
        assert len(hood.rows) < 0.8 * batch * 400 * 16
    torch.testing.assert_close(got, expected.detach(), atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason='numba is not installed')
@pytest.mark.parametrize(('batch', 'width', 'groups'), [(1, 32, 8), (2, 48, 8), (1, 16, 0)])
def test_the_packed_kernel_equals_the_torch_path(monkeypatch, batch, width, groups) -> None:
    torch.manual_seed(6)
    layer = GeLatto(width, width, 0.3, 16, True, groups).eval()
    points, feats = torch.randn(batch, 500, 3) * 1.5, torch.randn(batch, 500, width)
    with torch.inference_mode():
        hood = layer.neighbours(points)
        fused = layer(points, feats, hood)
        monkeypatch.setattr(kernels, 'HAVE_NUMBA', False)
        plain = layer(points, feats, hood)
    assert isinstance(hood, PackedHood)
    torch.testing.assert_close(fused, plain, atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason='numba is not installed')
def test_the_packed_kernel_softmax_holds_far_below_the_groups_maximum() -> None:
    # centre 1's scores are ~300 below centre 0's: shifted by the group's maximum, their
    # exponentials underflow to zero, and the kernel redoes that centre with its own maximum
    score = torch.tensor([[0.0, -1.0, -300.0, -301.0, -302.0]])
    rows, cols = torch.tensor([0, 0, 1, 1, 1]), torch.tensor([0, 1, 0, 1, 2])
    vals = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    pos = torch.zeros(5, 2)
    out = kernels.attend_packed(score, rows, cols, vals, pos, 2)
    want = torch.stack(
        [
            torch.softmax(score[0, :2], 0) @ vals[:2],
            torch.softmax(score[0, 2:], 0) @ vals,
        ]
    )
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, want, atol=1e-6, rtol=1e-6)


def test_the_encoder_gives_the_same_encoding_packed_or_not(monkeypatch) -> None:
    import relato_core.model.attention as attention

    torch.manual_seed(5)
    net = ReLaTo(ArchitectureConfig(refinement='local'), ModelConfig(variant='yaw')).eval()
    pts = torch.randn(1, 1024, 3) * torch.tensor([15.0, 15.0, 1.0])
    with torch.inference_mode():
        packed = net.encode(pts)
        monkeypatch.setattr(attention, 'PACK_BELOW', 0.0)
        dense = net.encode(pts)
    torch.testing.assert_close(packed.dec, dense.dec, atol=1e-5, rtol=1e-5)
    for a, b in zip(packed.levels, dense.levels, strict=True):
        torch.testing.assert_close(a.feats, b.feats, atol=1e-5, rtol=1e-5)


def test_in_place_consistency_equals_the_differentiable_one() -> None:
    torch.manual_seed(1)
    src = torch.randn(2, 500, 3)
    tgt = src + 0.05 * torch.randn(2, 500, 3)
    tgt[:, :100] += 3.0 * torch.randn(2, 100, 3)  # outliers
    expected = consistency_scores(src, tgt, 0.2)
    with torch.no_grad():
        got = consistency_scores(src, tgt, 0.2)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)
    assert float(got[:, 100:].mean()) > 3.0 * float(got[:, :100].mean())  # outliers score low


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason='numba is not installed')
def test_the_compatibility_kernel_is_the_exact_matrix(monkeypatch) -> None:
    from relato_core.model.pooling import _compatibility

    torch.manual_seed(7)
    src = torch.randn(2, 300, 3) * 0.5
    tgt = src + 0.003 * torch.randn(2, 300, 3)
    tgt[:, :60] += torch.randn(2, 60, 3)  # outliers
    got = _compatibility(src, tgt, 0.05)
    s, t = src.double(), tgt.double()
    d = torch.cdist(s, s, compute_mode='donot_use_mm_for_euclid_dist') - torch.cdist(
        t, t, compute_mode='donot_use_mm_for_euclid_dist'
    )
    exact = (1.0 - (d / 0.05) ** 2).clamp_min(0.0)
    torch.testing.assert_close(got.double(), exact, atol=2e-5, rtol=0.0)
    monkeypatch.setattr(kernels, 'HAVE_NUMBA', False)  # the torch path: the expanded cdist
    torch.testing.assert_close(_compatibility(src, tgt, 0.05), got, atol=2e-3, rtol=0.0)


def test_an_encoding_survives_the_trip_through_numpy() -> None:
    torch.manual_seed(2)
    net = ReLaTo(ArchitectureConfig(refinement='local')).eval()
    pts = torch.randn(1, 256, 3) * 10.0
    with torch.inference_mode():
        enc = net.encode(pts)
        back = Encoded.from_numpy(enc.to_numpy())
        a, b = net.match(enc, enc), net.match(back, back)
    for key in ('coarse', 'refined'):
        torch.testing.assert_close(a[key], b[key], atol=0.0, rtol=0.0)


def test_a_cold_pair_builds_the_small_gicp_side_of_its_target_only() -> None:
    rng = np.random.default_rng(3)
    target = rng.uniform(-20.0, 20.0, (20000, 3))
    target[:, 2] *= 0.1
    source = target + np.array([0.3, 0.0, 0.0])
    cfg = RelatoConfig().replace('pipeline', coarse='none', fallback='none')
    reg = Registrar(cfg)
    res = reg.register(source, target)
    src, tgt = reg.prepare(source), reg.prepare(target)  # the cached clouds of the call
    assert res.success
    assert len(src.points) > cfg.refine.source_points  # GICP takes a strided subset
    assert tgt._gicp is not None and src._gicp is None  # ~9 ms a scan not spent
    assert src.usable and src.gicp is not None  # built on demand (odometry: the next target)
    reg.close()


def _procrustes_cases() -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]:
    g = torch.Generator().manual_seed(4)
    src = torch.randn(3, 200, 3, generator=g, dtype=torch.float64)
    R = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    tgt = src @ R.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    w = torch.rand(3, 200, generator=g, dtype=torch.float64)
    bad_w = w.clone()
    bad_w[0] = 0.0  # no weight
    bad_w[1, :198] = 0.0  # too few points
    bad_w[2, :5] = float('nan')
    nan_src = src.clone()
    nan_src[1, :10] = float('inf')
    line = torch.zeros(1, 50, 3, dtype=torch.float64)
    line[0, :, 0] = torch.arange(50.0)  # collinear: rotation not unique
    return [
        (src, tgt, w),
        (src.float(), tgt.float(), None),
        (src, tgt, bad_w),
        (nan_src, tgt, w),
        (line, line + 1.0, None),
    ]


@pytest.mark.parametrize('case', range(5))
def test_the_numpy_procrustes_equals_the_differentiable_one(case: int) -> None:
    from relato_core.geometry import weighted_procrustes

    src, tgt, w = _procrustes_cases()[case]
    T_ref, valid_ref = weighted_procrustes(src, tgt, w)  # grad enabled: the torch path
    with torch.no_grad():
        T, valid = weighted_procrustes(src, tgt, w)
    assert T.dtype == T_ref.dtype and T.shape == T_ref.shape
    assert torch.equal(valid, valid_ref)
    torch.testing.assert_close(T, T_ref, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize('radius', [0.05, 0.2, 5.0])
def test_the_bounded_tree_ball_query_equals_the_dense_one(radius: float) -> None:
    from relato_core.geometry import ball_query

    g = torch.Generator().manual_seed(5)
    ref = torch.rand(2, 700, 3, generator=g)
    query = torch.rand(2, 300, 3, generator=g) * 1.2  # some far from every point
    idx, mask = ball_query(query, ref, radius, 16)  # KD-tree, bounded search
    dense_idx, dense_mask = ball_query(query, ref.requires_grad_(), radius, 16)  # cdist
    assert torch.equal(mask, dense_mask) and torch.equal(idx, dense_idx)


_PEAK_PROBE = """
import mmap, sys
import numpy as np
from relato_lab.benchmark import _PeakRss
with _PeakRss() as mem:
    block = mmap.mmap(-1, 64 << 20)  # fresh pages (not the kept heap), then touched
    np.frombuffer(block, np.uint8)[::4096] = 1
    block.close()
print(mem.mib, mem._thread is None)
"""


def test_the_benchmark_reads_a_calls_peak_memory_without_a_sampler() -> None:
    """In a fresh interpreter, where nothing else allocates while the call runs (in the suite's
    process another test's threads could), so the bounds hold by construction: the 64 MiB
    touched, plus the interpreter's few MiB (measured 64.1)."""
    import subprocess

    out = subprocess.run(
        [sys.executable, '-c', _PEAK_PROBE], capture_output=True, text=True, check=True
    ).stdout.split()
    mib, kernel = float(out[0]), out[1] == 'True'
    assert 60.0 < mib < 80.0, mib
    if sys.platform.startswith('linux'):
        assert kernel  # the kernel's high-water mark, reset before the call


def test_the_passes_before_the_last_skip_the_refinement_and_change_no_answer(monkeypatch) -> None:
    """``NetworkEstimator``'s passes that only move the source run the pooling alone
    (``ReLaTo.pool``); the answer is the one of a full ``match`` on every pass."""
    from relato_core.model.inference import NetworkEstimator

    cfg = RelatoConfig().replace('architecture', refinement='local')
    cfg = cfg.replace('model', weights='none', iterations=3, iterate_min_translation=0.0)
    torch.manual_seed(6)
    est = NetworkEstimator(cfg)
    refinements = []
    rematch = est.net._rematch
    monkeypatch.setattr(est.net, '_rematch', lambda *a: refinements.append(1) or rematch(*a))
    rng = np.random.default_rng(6)
    tgt = rng.uniform(-25.0, 25.0, (6000, 3)) * np.array([1.0, 1.0, 0.08])
    src = tgt + np.array([6.0, 1.0, 0.0])
    out = est.estimate(src, tgt)
    assert out.passes == 3  # every pass moves the source (no threshold)
    assert len(refinements) == 1  # the last pass only

    # the reference: a full match on every pass, the source moved by the coarse steps
    net, src_p, tgt_p = est.net, est.prepare(src), est.prepare(tgt)
    moved = np.eye(4)
    with torch.inference_mode():
        tgt_enc = net.encode(torch.from_numpy(tgt_p.net_points)[None])
        for _ in range(3):
            pts = src_p.net_points @ moved[:3, :3].T + moved[:3, 3]
            full = net.match(net.encode(torch.from_numpy(pts.astype(np.float32))[None]), tgt_enc)
            step, last = full['coarse'][0].double().numpy(), moved
            moved = step @ moved
    # Float32 network: 1e-6 is a few ulps of an 8 m translation (measured: 0, the same kernels
    # in the same order, under ATEN_CPU_CAPABILITY default/avx2, 1 and 2 threads); a pass too
    # many or too few moves the answer by metres.
    np.testing.assert_allclose(out.coarse, moved, atol=1e-6)
    np.testing.assert_allclose(out.refined, full['refined'][0].double().numpy() @ last, atol=1e-6)
    assert len(out.candidates) == full['candidates'].shape[1]
