"""python -m metafly.sweep: a 2-worker local Ray sweep of quick Fig. 11
equals the serial run; failed tasks are retried; a run that keeps failing
is named, the rest merged, and the exit status is 1."""

from __future__ import annotations

from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install ray)")

from metafly import _metafly  # noqa: E402
from metafly.sweep import main  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _common(root: Path) -> list[str]:
    return ["--quick", "--expert", str(root / "policies" / "expert.json"), "--policy", str(root / "policies" / "meta-default.json")]


def test_quick_fig11_on_ray_equals_the_serial_run(local_ray, root: Path, tmp_path: Path, capsys) -> None:
    ray_dir, serial_dir = tmp_path / "ray", tmp_path / "serial"
    status = main(["fig11", *_common(root), "--out", str(ray_dir), "--compare-serial", str(serial_dir)])
    out = capsys.readouterr()
    assert status == 0, out.out + out.err
    assert "all 3 CSV files identical to the serial run" in out.out
    assert "wall time: Ray sweep" in out.out
    for name in ("fig11_runs.csv", "fig11_steps.csv", "fig11_episodes.csv", "fig11_steps.png", "fig11_episodes.png"):
        assert (ray_dir / name).read_bytes() == (serial_dir / name).read_bytes(), name
    # Progress names every run.
    for label in ("PPO", "GAIL", "Reptile", "Reptile+GAIL"):
        assert f"{label} seed 1: done" in out.err
    rows = (ray_dir / "fig11_runs.csv").read_text().splitlines()
    assert {r.split(",")[0] for r in rows[1:]} == {"PPO", "GAIL", "Reptile", "Reptile+GAIL"}


def test_failing_runs_are_retried_or_reported(local_ray, root: Path, tmp_path: Path, capsys) -> None:
    serial = tmp_path / "serial"
    _metafly.experiment_serial(
        "fig11", quick=True, seeds=None, out_dir=str(serial), expert=str(root / "policies" / "expert.json"), policy=None
    )
    out_dir = tmp_path / "faulty"
    status = main(["fig11", *_common(root), "--out", str(out_dir), "--retries", "1", "--inject-failure", "GAIL,Reptile:once"])
    out = capsys.readouterr()
    assert status == 1
    assert "1 run(s) failed and are missing from the merge: #1 GAIL seed 1" in out.out
    assert "#1 GAIL seed 1: FAILED after 1 retries" in out.err
    # Reptile failed once and was retried; every run but GAIL is merged,
    # with exactly the serial run's rows.
    want = [r for r in (serial / "fig11_runs.csv").read_text().splitlines() if not r.startswith("GAIL,")]
    assert (out_dir / "fig11_runs.csv").read_text().splitlines() == want
    assert any(r.startswith("Reptile,") for r in want)


def test_unsweepable_experiment_is_refused(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["fig9"])
    assert e.value.code == 2
    assert "sweepable: fig11, fig12, table3, fig13, fig14" in capsys.readouterr().err
