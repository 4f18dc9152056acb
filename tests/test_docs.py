"""The user documentation names only what exists: every repository path in README.md,
CHANGELOG.md and docs/*.md exists, every `python -m parlbm ...` command parses with the CLI's
own parser (and each subcommand answers --help), every `python -m parlbm.MODULE` is a module,
every `make TARGET` is a Makefile target, every doc links only to files that exist, and
docs/scenes.md is exactly what the generator writes from the scene validator (so a scene key
cannot be missing from it). Fast: no run, no benchmark."""
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]

# where a path names something a run or the set-up writes, not a file of the repository
GENERATED = ("runs/", "bench-results/", "DIR/", "snapshots/", "checkpoints/", "report/", ".venv/", "~", "/", "$")
PATHLIKE = re.compile(r"^[A-Za-z0-9_.\-/]+$")
PLACEHOLDER = re.compile(r"(^|[/.])[A-Z][A-Z0-9_]+($|[/.])")  # SCENE.toml, DIR/..., FILE.png, NNNNNNNN.h5
CMD = re.compile(r"python -m parlbm((?:\.\w+)?)((?:[ \t]+[^ \t`#|;&]+)*)")
MAKE = re.compile(r"\bmake[ \t]+([a-z][\w-]*)")


def _texts():
    return [(p, p.read_text()) for p in DOCS if p.exists()]


def _spans(text):
    """Inline code spans and the lines of fenced code blocks."""
    blocks = re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M)
    rest = re.sub(r"^```[^\n]*\n.*?^```", "", text, flags=re.S | re.M)
    out = [line for b in blocks for line in b.splitlines()]
    out += re.findall(r"`([^`\n]+)`", rest)
    return out


def _paths():
    found = set()
    for doc, text in _texts():
        for span in _spans(text):
            for tok in re.split(r"[\s,()]+", span):
                tok = tok.rstrip(":;.")
                if not tok or not PATHLIKE.match(tok) or tok.startswith(GENERATED) or PLACEHOLDER.search(tok):
                    continue
                if "/" in tok or tok.endswith((".py", ".toml", ".md", ".sh")):
                    if re.match(r"^[\d.]+/", tok) or tok in ("m/s", "m/s^2", "kg/m^3"):
                        continue  # a unit or a ratio, not a path
                    found.add((doc.name, tok))
    return sorted(found)


def _commands():
    found = set()
    for doc, text in _texts():
        for span in _spans(text):
            span = span.split(" #")[0]
            for m in CMD.finditer(span):
                found.add((doc.name, m.group(1), m.group(2).strip()))
    return sorted(found)


def test_docs_exist_and_link_to_each_other():
    readme = (REPO / "README.md").read_text()
    for page in ("docs/scenes.md", "docs/validation.md", "docs/performance.md", "docs/architecture.md",
                 "CHANGELOG.md"):
        assert (REPO / page).exists(), page
        assert f"]({page}" in readme, f"README.md does not link to {page}"


def _anchors(text):
    """GitHub's heading anchors: lower case, punctuation dropped, spaces as hyphens."""
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.*)$", text, flags=re.M)}


def test_markdown_links_point_to_files_and_headings():
    for doc, text in _texts():
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", text):
            if re.match(r"^[a-z]+:", target):
                continue  # http(s), mailto
            page = doc.parent / target if target else doc
            assert page.exists(), f"{doc.name}: link to {target} (no such file)"
            if anchor:
                assert anchor in _anchors(page.read_text()), f"{doc.name}: link to {target}#{anchor} (no such heading)"


@pytest.mark.parametrize("doc,path", _paths())
def test_named_repository_paths_exist(doc, path):
    assert (REPO / path).exists(), f"{doc} names {path}, which is not in the repository"


def test_commands_parse():
    from parlbm.cli import build_parser

    cmds = _commands()
    assert any(sub == "" for _, sub, _ in [(d, m, a) for d, m, a in cmds]), "no python -m parlbm command found"
    for doc, module, args in cmds:
        if module:  # python -m parlbm.X: a module of the package (not run: they may be benchmarks)
            assert (REPO / "parlbm" / (module[1:] + ".py")).exists(), f"{doc}: python -m parlbm{module}"
            continue
        words = [w for w in shlex.split(re.sub(r"\[[^\]]*\]|\.\.\.", " ", args)) if not w.startswith("$")]
        if words == ["--version"] or words[:1] == ["--help"]:
            continue
        try:
            build_parser().parse_args(words)
        except SystemExit as exc:
            pytest.fail(f"{doc}: `python -m parlbm {args}` does not parse ({exc.code})")


def test_each_subcommand_answers_help_and_version():
    subs = sorted({shlex.split(a)[0] for _, m, a in _commands() if not m and a and not a.startswith("-")})
    assert subs, "no subcommand named in the docs"
    for sub in subs:
        r = subprocess.run([sys.executable, "-m", "parlbm", sub, "--help"], cwd=REPO, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and "usage:" in r.stdout, (sub, r.stderr)
    r = subprocess.run([sys.executable, "-m", "parlbm", "--version"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    from parlbm import __version__

    assert r.returncode == 0 and r.stdout.strip() == f"parlbm {__version__}", (r.stdout, r.stderr)
    changelog = (REPO / "CHANGELOG.md").read_text()
    assert f"## {__version__}" in changelog, "CHANGELOG.md has no entry for the package version"


def test_make_targets_exist():
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([\w-]+):", makefile, flags=re.M))
    for doc, text in _texts():
        for span in _spans(text):
            for t in MAKE.findall(span):
                assert t in targets, f"{doc}: make {t} (no such target)"


def test_scene_reference_is_generated_from_the_validator():
    from parlbm import scene as S
    from parlbm.scene_docs import DOC, generate

    text = generate()  # raises if a validator key has no entry (or an entry has no key)
    assert DOC.read_text() == text, "docs/scenes.md is out of date: run python -m parlbm.scene_docs"
    for key in S.TOP_KEYS:
        assert f"| `{key}` |" in text, key


def test_readme_scene_example_is_a_valid_scene():
    import tomllib

    from parlbm.scene import scene_from_dict

    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"^```toml\n(.*?)^```", text, flags=re.S | re.M)
    assert blocks, "README.md has no TOML scene example"
    for b in blocks:
        scene_from_dict(tomllib.loads(b))


def test_named_tests_exist():
    """`tests/FILE.py::test_name` in the docs: the file has that test function."""
    seen = 0
    for doc, text in _texts():
        for path, name in re.findall(r"(tests/[\w/]+\.py)::(\w+)", text):
            f = REPO / path
            assert f.exists(), f"{doc.name}: {path}"
            assert re.search(rf"^def {name}\(", f.read_text(), flags=re.M), f"{doc.name}: {path}::{name}"
            seen += 1
    assert seen, "no test named in the docs"


def test_dambreak_plot_script_reads_a_series(tmp_path):
    """docs/plots/dambreak_front.py on a small synthetic series.csv (no run)."""
    pytest.importorskip("matplotlib")
    with open(tmp_path / "series.csv", "w") as fh:
        fh.write("time,step,front_position_x\n")
        for i in range(25):
            t = 0.01 * i
            fh.write(f"{t},{i},{0.0572 + 2.0 * t}\n")
    r = subprocess.run([sys.executable, str(REPO / "docs" / "plots" / "dambreak_front.py"), str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "dambreak_front.png").stat().st_size > 0


def test_user_docs_carry_no_development_history_words():
    """History goes to CHANGELOG.md; the user documentation speaks of the code as it is."""
    for doc, text in _texts():
        for word in ("session", "sessions"):
            assert not re.search(rf"\b{word}\b", text, flags=re.I), f"{doc.name} says '{word}'"


def test_slump_plot_script_reads_a_snapshot(tmp_path):
    """docs/plots/slump_profile.py on a synthetic planar slump whose height follows the
    thin-layer limit exactly: it finds the footprint and prints band errors within 2%."""
    pytest.importorskip("matplotlib")
    import json

    import h5py
    import numpy as np

    dx, tau_y, rho, L = 1e-3, 5.0, 1000.0, 0.1
    x = (np.arange(150) + 0.5) * dx
    h = np.sqrt(2 * tau_y * np.clip(L - x, 0, None) / (rho * 9.81))
    nz = 20
    z = np.arange(nz) * dx
    fill = np.clip((h[:, None] - z[None, :]) / dx, 0, 1)  # (x, z) liquid fraction of each cell
    fill = np.repeat(fill[:, None, :], 4, axis=1)
    (tmp_path / "snapshots").mkdir()
    with h5py.File(tmp_path / "snapshots" / "00000010.h5", "w") as f:
        f["fields/fill"] = fill
        f.attrs["dx"] = dx
    (tmp_path / "run.json").write_text(json.dumps({"scene": {"fluid": {"yield_stress": tau_y, "density": rho}}}))
    r = subprocess.run([sys.executable, str(REPO / "docs" / "plots" / "slump_profile.py"), str(tmp_path), "--planar"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("thin-layer limit"))
    assert float(line.rsplit("mean", 1)[1].strip().rstrip("%")) < 2.0, line
    assert (tmp_path / "slump_profile.png").stat().st_size > 0
