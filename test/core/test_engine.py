"""``model.engine: compile``: the encoder through torch.compile gives eager's answers; what it
cannot run (another shape, autograd, a failed compile) runs eager.

The first compile of a fresh machine takes up to ~90 s (inductor's cache makes later ones a few
seconds); one module-scoped estimator pays it once.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from relato_core.config import RelatoConfig
from relato_core.geometry import rot_z
from relato_core.model.compiled import CompiledEmbed
from relato_core.model.inference import NetworkEstimator

sys.path.insert(0, str(Path(__file__).parent))
from test_model import scene  # noqa: E402

# inductor's own imports (torch 2.13) warn about torch.jit's deprecation
pytestmark = pytest.mark.filterwarnings('ignore:`torch.jit.script_method` is deprecated')


def _street(n: int = 20000, seed: int = 0) -> np.ndarray:
    """A scan-sized street (the network's 1,024 points come out of its preprocessing)."""
    return scene(n, seed) * np.float32(1.5)


@pytest.fixture(scope='module')
def estimators() -> tuple[NetworkEstimator, NetworkEstimator]:
    torch.set_num_threads(1)
    eager = NetworkEstimator(RelatoConfig())
    compiled = NetworkEstimator(RelatoConfig().replace('model', engine='compile'))
    compiled.warm_up(passes=1)  # the compile
    if compiled.engine_status != 'compile':
        pytest.skip(f'torch.compile is not usable here: {compiled.engine_status}')
    return eager, compiled


def _pair() -> tuple[np.ndarray, np.ndarray]:
    tgt = _street()
    T = rot_z(math.radians(70.0))
    T[:3, 3] = [2.5, -1.0, 0.0]
    Ti = np.linalg.inv(T)
    return (tgt @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32), tgt


def test_compiled_encoder_gives_the_eager_answer(estimators) -> None:
    eager, compiled = estimators
    src, tgt = _pair()
    a, b = eager.estimate(src, tgt), compiled.estimate(src, tgt)
    assert a.passes == b.passes
    np.testing.assert_allclose(b.coarse, a.coarse, atol=1e-4)
    np.testing.assert_allclose(b.refined, a.refined, atol=1e-4)
    # the features themselves, level by level
    pts = torch.from_numpy(eager.prepare(tgt).net_points)[None]
    with torch.inference_mode():
        ea, eb = eager.net.encode(pts), compiled.net.encode(pts)
    for la, lb in zip(ea.levels, eb.levels, strict=True):
        assert torch.equal(la.idx, lb.idx) and torch.equal(la.points, lb.points)
        assert float((la.feats - lb.feats).abs().max()) < 1e-4
    assert float((ea.dec - eb.dec).abs().max()) < 1e-4


def test_what_the_compiled_encoder_does_not_cover_runs_eager(estimators) -> None:
    """A batch of two (training's), another cloud size or autograd: eager, not a recompile."""
    _, compiled = estimators
    engine = compiled.net.engine
    n = engine.num_points
    with torch.inference_mode():
        assert engine.applies(torch.zeros(1, n, 3))
        assert not engine.applies(torch.zeros(2, n, 3))
        assert not engine.applies(torch.zeros(1, n // 2, 3))
    with torch.enable_grad():
        assert not engine.applies(torch.zeros(1, n, 3))


def test_a_failed_compile_leaves_the_network_eager(monkeypatch) -> None:
    """No C++ compiler on the robot, an old torch: a warning, then eager answers."""
    eager = NetworkEstimator(RelatoConfig())
    est = NetworkEstimator(RelatoConfig().replace('model', engine='compile'))
    assert isinstance(est.net.engine, CompiledEmbed)

    def broken(*args, **kwargs):
        raise RuntimeError("backend='inductor' raised:\nCppCompileError: no C++ compiler\ndetail")

    monkeypatch.setattr(est.net.engine, '_fn', broken)
    src, tgt = _pair()
    a, b = eager.estimate(src, tgt), est.estimate(src, tgt)
    np.testing.assert_array_equal(a.refined, b.refined)
    # the error's first two lines (inductor's first says only that it raised)
    failed = "RuntimeError: backend='inductor' raised: / CppCompileError: no C++ compiler"
    assert est.engine_status == f'eager (compile failed: {failed})'


def test_engine_is_validated() -> None:
    from relato_core.errors import ConfigError

    with pytest.raises(ConfigError, match='model.engine'):
        RelatoConfig().replace('model', engine='onnx').validate()
