"""The docs' Python example (docs/examples/stage_tour.py) runs against a real daemon and
writes its figure; the package README's example runs too."""

import re
import subprocess
import sys

from conftest import REPO


def test_stage_tour_moves_tracks_reads_and_plots(daemon, tmp_path):
    out = tmp_path / "tour.png"
    run = subprocess.run(
        [sys.executable, str(REPO / "docs/examples/stage_tour.py"), "--addr", daemon.addr,
         "--out", str(out), "--mcap", str(tmp_path / "tour.mcap")],
        capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "refused as expected: x target" in run.stdout, run.stdout
    assert re.search(r"circle: max error \d+\.\d+ µm", run.stdout), run.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 20_000  # two panels with data, not an empty figure
    # Fetched here and deleted on the daemon.
    assert (tmp_path / "tour.mcap").stat().st_size > 0
    assert not (daemon.record_dir / "tour.mcap").exists()


def test_package_readme_example_runs(daemon):
    readme = (REPO / "python/pas-client/README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert len(blocks) == 1
    code = blocks[0].replace('Stage("127.0.0.1:7700")', f'Stage("{daemon.addr}")')
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert "refused: out_of_range" in run.stdout, run.stdout
