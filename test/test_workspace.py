"""Workspace scan: reachability, the internal-singularity margin over the grid, the PNG and the CLI."""
import math

import numpy as np
import pytest

from par4_ros.codes import Code
from par4_ros.kinematics import Par4Kinematics
from par4_ros.model import Geometry, Par4Model
from par4_ros.workspace import draw, main, scan

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def kin():
    return Par4Kinematics(Par4Model.load())


@pytest.fixture(scope="module")
def result(kin):
    return scan(kin, resolution=25, phi_steps=5)


def test_scan_codes_agree_with_ik(kin, result):
    rng = np.random.default_rng(0)
    for _ in range(50):
        i, j, k, m = (rng.integers(0, n) for n in result.code.shape)
        X = [result.x[i], result.y[j], result.z[k], result.phi[m]]
        ik = kin.inverse(X)
        assert int(ik.code) == result.code[i, j, k, m]
        np.testing.assert_allclose(ik.margin, result.margin[i, j, k, m], atol=1e-12, equal_nan=True)


def test_margin_never_vanishes_for_motors_at_90_degrees(kin, result):
    """The paper's claim after eq. (16), checked over every feasible pose of the grid; the smallest
    margin's pose recomputed through the general eq. (16) gives the same value."""
    summary = result.summary()
    assert summary["feasible_fraction"] > 0.1
    assert summary["below_threshold"] == 0
    assert summary["margin_min"] > 0.3
    where = np.array(summary["margin_min_pose"])
    ik = kin.inverse(where)
    assert float(kin.internal_margin(where, ik.q)) == pytest.approx(summary["margin_min"], abs=1e-12)
    # It is a minimum of the grid: every feasible pose has at least that margin.
    assert np.nanmin(np.where(result.feasible, result.margin, np.nan)) == pytest.approx(summary["margin_min"])


def test_a_wide_plate_geometry_shows_vanishing_margins():
    """A plate wider than the base puts vertical forearms inside the workspace: the scan must find
    margins below the threshold there (the scan can see a singular layout, not just report highs)."""
    geometry = Geometry(plate_half_width=0.3, plate_rod_length=0.6, tool_offset=(0.0, 0.3, 0.0))
    kin = Par4Kinematics(Par4Model(geometry=geometry))
    result = scan(kin, resolution=31, phi_steps=3)
    assert result.summary()["below_threshold"] > 0
    assert result.summary()["margin_min"] < 0.05
    assert (result.code == Code.SINGULAR).any()


def test_draw_writes_a_png(result, tmp_path):
    path = tmp_path / "scan.png"
    draw(result, path)
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_cli(tmp_path, capsys):
    out = tmp_path / "ws.png"
    assert main(["--output", str(out), "--resolution", "11", "--phi-steps", "3"]) == 0
    assert out.read_bytes().startswith(PNG_MAGIC)
    printed = capsys.readouterr().out
    assert "margin_min:" in printed and "wrote" in printed
    bad_config = tmp_path / "bad.yaml"
    bad_config.write_text("/**:\n  ros__parameters:\n    geometry:\n      arm_length: -1.0\n")
    assert main(["--output", str(tmp_path / "x.png"), "--config", str(bad_config)]) == 2
    assert "geometry.arm_length" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--resolution", "1"])


def test_margin_min_over_phi_ignores_infeasible(result):
    m = result.margin_min_over_phi()
    feasible_any = result.feasible.any(axis=3)
    assert np.isnan(m[~feasible_any]).all()
    assert np.isfinite(m[feasible_any]).all()
    assert math.isclose(np.nanmin(m), result.smallest_margin()[0])
