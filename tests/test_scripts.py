"""The figure scripts run end to end on tiny inputs (no Dask: --workers 0)."""
import os
import re
import subprocess
import sys


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def script(name, *args, tmp):
    cmd = [sys.executable, os.path.join(ROOT, "scripts", name), "--workers", "0",
           "--dir", str(tmp / "runs"), "--media", str(tmp / "media"), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_fig8_means_balance_the_input(tmp_path):
    out = script("fig8.py", "--grains", "50000", "--mu0", "1", "0.5", "--L", "16", tmp=tmp_path)
    means = [float(m) for m in re.findall(r"mean J for t > 40: ([0-9.]+)", out)]
    assert len(means) == 2 and all(abs(m - 1) < 0.02 for m in means)
    assert (tmp_path / "media" / "fig8.png").stat().st_size > 10_000


def test_fig6_outflow_intervals_grow_as_mu0_falls(tmp_path):
    out = script("fig6.py", "--grains", "20000", "--mu0", "1", "0.3", "--L", "16", tmp=tmp_path)
    line = next(l for l in out.splitlines() if l.startswith("sigma_c=8"))
    values = dict(re.findall(r"mu0=([0-9.]+): ([0-9.]+)", line))
    assert float(values["0.3"]) > float(values["1.0"])
    assert (tmp_path / "media" / "fig6.png").exists()
