import json

import numpy as np

from jaxfml.cli import main


def test_simulate_tiny_writes_summary_and_plot(tmp_path, capsys):
    out = tmp_path / "sim"
    main(["simulate", "--preset", "tiny", "--time", "1.0", "--jet", "1.0", "--out", str(out),
          "--cache", str(tmp_path / "cache")])
    printed = capsys.readouterr().out
    assert "mean C_D" in printed
    summary = json.loads((out / "simulation.json").read_text())
    assert summary["max_div"] < 1e-4
    jet = summary["jet u=1"]
    assert np.isfinite(jet["cd_mean"]) and jet["cd_mean"] > 0
    assert (out / "simulation.png").stat().st_size > 10_000
    data = np.load(out / "simulation.npz")
    assert data["cd"].shape == (20,) and np.all(data["u"][10:] == 1.0)


def test_simulate_rejects_bad_control(tmp_path):
    import pytest

    from jaxfml.cfd import ConfigError

    with pytest.raises(ConfigError, match="|u| <= 1"):
        main(["simulate", "--preset", "tiny", "--jet", "1.5", "--out", str(tmp_path)])
