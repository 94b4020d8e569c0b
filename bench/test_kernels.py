"""numba kernels against a plain numpy reference, in one group: read the ratio."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import ROUNDS, WARMUP
import rti_tube as rt


@pytest.mark.parametrize("example", ["inertia_wheel"])
def test_kernel_block_numba(benchmark, replays, example):
    benchmark.group = f"kernels-{example}"
    rep = replays[example]
    blk = rep.ctrl.tr.tube_block
    K = rt.transcription.kernels

    x = rep.ctrl.plan.copy()

    def run():  # type: ignore[no-untyped-def]
        K.gather_points(x, blk.zidx, blk.zcoef, blk.zdata, blk.Z)
        blk.kernel.jac_nodes_into(blk.Z, blk.theta, blk.JOUT)

    benchmark.pedantic(run, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=20)


@pytest.mark.parametrize("example", ["inertia_wheel"])
def test_kernel_block_numpy_reference(benchmark, replays, example):
    """The same gather + Jacobian through the dense reference path (Kernel.jacobian per node)."""
    benchmark.group = f"kernels-{example}"
    rep = replays[example]
    blk = rep.ctrl.tr.tube_block
    x = rep.ctrl.plan.copy()

    def run():  # type: ignore[no-untyped-def]
        Z = blk.zdata + np.einsum("ket,ket->ke", blk.zcoef, np.where(blk.zidx >= 0, x[np.maximum(blk.zidx, 0)], 0.0))
        for k in range(Z.shape[0]):
            blk.kernel.jacobian(Z[k], blk.theta)

    benchmark.pedantic(run, rounds=10, warmup_rounds=2, iterations=1)
