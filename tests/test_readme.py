"""The README's API tour runs as written."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_readme_api_tour_runs(kitti_dir, monkeypatch):
  text = (ROOT / "README.md").read_text()
  blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
  assert blocks, "README has no python block"
  # The tour names the fixture by its default path; point it at the one in use.
  code = blocks[0].replace("../shared/data/kitti", str(kitti_dir))
  exec(compile(code, "README.md", "exec"), {})
