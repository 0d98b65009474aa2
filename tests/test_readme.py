"""The README stays true: under 10 KB, its snippet of jitted blocks runs, and the files it links exist."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_is_short_and_its_links_exist():
    assert len(README.encode()) < 10_000
    for link in re.findall(r"\]\(([^)#]+)\)", README):
        assert (ROOT / link).exists(), link


def test_readme_snippet_runs():
    code = README.split("```python\n", 1)[1].split("```", 1)[0]
    env: dict = {}
    exec(compile(code, "README.md", "exec"), env)
    assert env["traj"].K.shape == (50, 3, 3) and env["out"].h.shape == (1024, 6)
