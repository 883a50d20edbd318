"""The docs: the site builds with ``mkdocs build --strict`` (a broken link, a page left out
of the nav or a missing picture fails it), the README stays a front door, and the scenario
reference is what the config types say today."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from forcerig.rig import reference

ROOT = Path(__file__).resolve().parents[1]
MKDOCS = str(Path(sys.executable).with_name("mkdocs"))


def _build(root: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([MKDOCS, "build", "--strict", "-d", str(site)], cwd=root,
                          capture_output=True, text=True, timeout=300,
                          env={"PATH": str(Path(sys.executable).parent),
                               "NO_MKDOCS_2_WARNING": "1"})


def _copy(tmp_path: Path) -> Path:
    """The repository's docs, mkdocs.yml and README.md in a folder of their own."""
    root = tmp_path / "repo"
    shutil.copytree(ROOT / "docs", root / "docs",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("mkdocs.yml", "README.md"):
        shutil.copy(ROOT / f, root / f)
    return root


def test_the_site_builds_strict(tmp_path: Path) -> None:
    r = _build(ROOT, tmp_path / "site")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "WARNING" not in r.stdout + r.stderr, r.stdout + r.stderr
    home = (tmp_path / "site" / "index.html").read_text()
    # the home page is the README, its links into docs/ made relative
    assert "forcerig demo" in home and 'href="paper/"' in home
    assert 'src="demo-force.png"' in home
    for page in ("run-and-impair", "paper", "can", "live", "hosts", "realtime",
                 "writing-a-law", "wire", "tests", "scenario-reference"):
        assert (tmp_path / "site" / page / "index.html").is_file(), page


def test_every_page_is_in_the_nav() -> None:
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text().replace("!!python", "#"))
    listed = {next(iter(item.values())) for item in cfg["nav"]}
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert pages | {"index.md"} == listed


def test_a_broken_link_fails_the_build(tmp_path: Path) -> None:
    # the strictness is real: what a reader would meet as a dead link stops the build
    root = _copy(tmp_path)
    page = root / "docs" / "tests.md"
    page.write_text(page.read_text() + "\nSee [the missing page](no-such-page.md).\n")
    r = _build(root, tmp_path / "site")
    assert r.returncode != 0
    assert "no-such-page.md" in r.stdout + r.stderr


def test_the_readme_is_a_front_door() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, len(lines)
    text = "\n".join(lines)
    assert "./dev demo" in text and "./dev test" in text  # the two commands
    assert "docs/demo-force.png" in text  # the headline's picture
    for page in sorted((ROOT / "docs").glob("*.md")):  # where to go next: every page
        assert f"](docs/{page.name})" in text, page.name


def test_the_scenario_reference_is_up_to_date() -> None:
    # regenerate with: python -m forcerig.rig.reference > docs/scenario-reference.md
    assert (ROOT / "docs" / "scenario-reference.md").read_text() == reference.reference()


def test_the_reference_names_every_key_with_its_type_default_and_equations() -> None:
    from forcerig.rig.scenario import SECTIONS

    page = reference.reference()
    import msgspec

    for name, cls in SECTIONS.items():
        for f in msgspec.inspect.type_info(cls).fields:
            assert f"| `{name}.{f.name}` |" in page, f"{name}.{f.name}"
    row = next(ln for ln in page.splitlines() if ln.startswith("| `controller.k_f` |"))
    assert "| number | `0.5` | a finite number >= 0 |" in row and row.endswith(
        "| (5.20), (5.22) |")
    row = next(ln for ln in page.splitlines() if ln.startswith("| `run.clock` |"))
    assert "one of lockstep, realtime" in row
    assert "| `link.LINK.jitter_dist` | `\"uniform\"` |" in page
