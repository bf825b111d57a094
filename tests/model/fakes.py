"""Helpers of the model tests: what every CPU reaches against the authors' fixture."""

from __future__ import annotations

#: What every CPU reaches against the authors' fixture (public_fixture.npz), per output and statistic.
#: The fixture's weights are near random, so its cost distributions are flat and a float32 rounding
#: difference of the machine's convolutions (features ~5e-5 apart) flips integer hypothesis planes
#: of the 1/4 and 1/2 stages; check_fixture.py's tolerant tier is reached on some CPUs and missed on
#: others for that reason alone (docs/export.md, "The authors' fixture is ill-conditioned"). Measured
#: worst on the AMD EPYC (AVX2), 1 and 2 threads, the reference op order, the fast path, the export
#: rewrites, ONNX Runtime and OpenVINO: 1/8 mean 3.4e-4 px and max 6.7e-3 px; 1/4 median 4.3e-4 px,
#: 0.83 % of pixels > 0.5 px; final median 3.3e-3 px, 3.1 % > 0.5 px. The limits leave 1.5-5x; a
#: systematic error fails them by far (a Mish off by 1e-5 relative: 1/8 mean 3.6e-3 px; a wrong range
#: resize, dropped range scalars, BN eps 1e-3: most pixels off by more than 0.5 px). The cascade
#: math itself is checked bit for bit from the authors' intermediate tensors (test_cfnet.py).
FIXTURE_EVERY_CPU = {
    "out2_disp_s4": {"mean_abs": 1e-3, "max_abs": 2e-2},
    "out1_disp_s3": {"median_abs": 5e-3, "frac_gt_0.5": 0.02},
    "out0_disp_s2_final": {"median_abs": 5e-3, "frac_gt_0.5": 0.06},
}


def fixture_failures(report: dict, what: str) -> list[str]:
    """The statistics of a check_against_fixture ``report`` over :data:`FIXTURE_EVERY_CPU`'s limits
    (empty: conformant on any CPU). Logs which of check_fixture.py's tiers ``what`` reached here:
    reported, not asserted, because on this fixture that depends on the CPU."""
    import logging

    log = logging.getLogger("tests.model.fixture")
    tier = "exact" if report["exact"] else "tolerant" if report["passed"] else "neither (planes flipped)"
    log.warning("%s on the authors' fixture: %s tier on this CPU; %s", what, tier, report["failures"] or "")
    failures = [f for f in report["failures"] if "digest" in f or "shape" in f or "non-finite" in f]
    for case, stats in report["cases"].items():
        for name, limits in FIXTURE_EVERY_CPU.items():
            for stat, limit in limits.items():
                if stats[name][stat] > limit:
                    failures.append(f"{case}/{name}: {stat}={stats[name][stat]:.4g} > {limit:g}")
    return failures
