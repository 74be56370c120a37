"""The documentation site builds without a warning, and none of its links points nowhere.

The site (``docs/``, Sphinx + furo + MyST Markdown) is built once per session into a temporary
directory, as ``make docs`` builds it into ``docs/_build/html``: warnings are errors, so a
cross-reference to a missing page or heading and an autodoc docstring that is not valid
reStructuredText fail the build. The built HTML is then read back: every relative ``href`` and
``src`` must name a file of the site and, with a ``#fragment``, an ``id`` in that file. The
README, the front door, links into the same pages.
"""

from __future__ import annotations

import html.parser
import importlib.util
import os
import pathlib
import re
import subprocess
import sys
import urllib.parse

import pytest

ROOT = pathlib.Path(__file__).parent.parent
DOCS = ROOT / "docs"
README = ROOT / "README.md"

_MISSING = [name for name in ("sphinx", "furo", "myst_parser")
            if importlib.util.find_spec(name) is None]
needs_sphinx = pytest.mark.skipif(
    bool(_MISSING), reason=f"the docs extra is not installed (no {', '.join(_MISSING)}): "
    "pip install -e '.[docs]' (make test installs it)")


@pytest.fixture(scope="session")
def built_site(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """The site built with warnings as errors; fails with Sphinx's output if it does not build."""
    out = tmp_path_factory.mktemp("docs_html")
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-b", "html", "-W", "--keep-going", "-q",
         "-j", "auto", "-d", str(out / ".doctrees"), str(DOCS), str(out)],
        capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    problems = [line for line in proc.stderr.splitlines() if "WARNING" in line or "ERROR" in line]
    assert proc.returncode == 0 and not problems, (
        f"sphinx-build failed (exit {proc.returncode}):\n" + "\n".join(problems or [proc.stderr]))
    return out


class _Links(html.parser.HTMLParser):
    """The ids of one HTML page and the relative links it makes."""

    def __init__(self) -> None:
        super().__init__()
        self.ids: set[str] = set()
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if value is None:
                continue
            if name == "id" or (tag == "a" and name == "name"):
                self.ids.add(value)
            elif name in ("href", "src") and not urllib.parse.urlsplit(value).scheme \
                    and not value.startswith("//"):
                self.links.append(value)


def _parse(page: pathlib.Path) -> _Links:
    parser = _Links()
    parser.feed(page.read_text(encoding="utf-8"))
    return parser


@needs_sphinx
def test_the_site_builds_with_every_page(built_site: pathlib.Path) -> None:
    pages = {p.stem for p in DOCS.glob("*.md")}
    assert {"index", "install", "environment", "controllers", "study", "results",
            "learned-baselines", "training", "distributed", "benchmarks", "design", "tuning",
            "solver", "contact", "robots"} <= pages
    for name in pages:
        assert (built_site / f"{name}.html").is_file(), name
    for package in ("envs", "agents", "evaluation", "training", "robots", "cli"):
        assert (built_site / "api" / f"{package}.html").is_file(), package
    # the generated parameter table and the env's docstring tables are real tables
    environment = (built_site / "environment.html").read_text(encoding="utf-8")
    assert "<td><p><code" in environment or "<td><code" in environment
    api_envs = (built_site / "api" / "envs.html").read_text(encoding="utf-8")
    assert api_envs.count("<table") >= 3 and "ocp_delay" in api_envs


@needs_sphinx
def test_every_internal_link_resolves(built_site: pathlib.Path) -> None:
    pages = {page: _parse(page) for page in built_site.rglob("*.html")}
    broken = []
    n_links = 0
    for page, parsed in pages.items():
        for link in parsed.links:
            path, _, fragment = link.partition("#")
            path = path.partition("?")[0]
            target = (page.parent / urllib.parse.unquote(path)).resolve() if path else page
            n_links += 1
            if not target.is_file():
                broken.append(f"{page.relative_to(built_site)}: {link} (no file)")
            elif fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if urllib.parse.unquote(fragment) not in ids:
                    broken.append(f"{page.relative_to(built_site)}: {link} (no such id)")
    assert n_links > 1000
    assert not broken, "\n".join(broken)


def test_the_api_reference_documents_every_public_module() -> None:
    documented = set()
    for page in (DOCS / "api").glob("*.md"):
        documented |= set(re.findall(r"^\.\. automodule:: ([\w.]+)", page.read_text(), re.M))
    modules = set()
    for path in (ROOT / "fbmpc_gym").rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if any(part.startswith("_") for part in parts[1:]) and parts[-1] != "__init__":
            continue
        modules.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    missing = sorted(modules - documented)
    assert not missing, f"modules missing from docs/api/ (add an automodule): {missing}"


def test_the_readme_is_a_front_door() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert "\nmake demo\nmake test\n" in text
    for link in re.findall(r"\]\(((?:docs|examples)/[^)#\s]+)", text):
        assert (ROOT / link).is_file(), link
    assert "docs/figures/" in text


@pytest.mark.slow
def test_the_readme_example_runs() -> None:
    """The README's Python example, on a 3.6 s episode (the circle starts at 3 s)."""
    pytest.importorskip("stable_baselines3")
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    short = code.replace('gym.make("fbmpc_gym/IiwaPolishing-v0", ',
                         'gym.make("fbmpc_gym/IiwaPolishing-v0", max_episode_steps=1800, ')
    assert short != code
    proc = subprocess.run([sys.executable, "-c", short], capture_output=True, text=True, cwd=ROOT,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"E_P \d+\.\d\d mm, E_λ \d+\.\d\d N", proc.stdout), proc.stdout
