""".gitignore covers what the README's Usage commands write into the checkout (issue 40), and
none of the project's own files.

The output paths are read from the Usage block itself (``--out``, ``--workdir``, the demo's
``<image stem>_plan.png``, the synthetic scenes' cache), so a command added there with a new
output folder fails here until .gitignore has it. Asks ``git check-ignore --no-index`` (the
rules, not the index).
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _usage_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    usage = text.split("## Usage", 1)[1]
    block = usage.split("```bash", 1)[1].split("```", 1)[0]
    return [ln.split("  #")[0].strip() for ln in block.splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]


def written_paths(commands) -> list[str]:
    """The checkout paths the commands write (relative; a folder ends with /)."""
    out = {"cache/synthetic_default/"}                  # configs/synthetic.py's data.root
    for cmd in commands:
        for flag in ("--out", "--workdir"):
            for value in re.findall(rf"{flag}[= ](\S+)", cmd):
                if not value.startswith("/"):
                    out.add(value if "." in Path(value).name else value.rstrip("/") + "/")
        if cmd.startswith("python demo.py") and "--out" not in cmd:
            image = re.search(r"--image (\S+)", cmd)[1]
            out.add(Path(image).stem + "_plan.png")
        if cmd.startswith("python evaluate.py --ckpt"):
            out.add(re.search(r"--ckpt (\S+)", cmd)[1].rstrip("/") + "/eval/")
        if cmd.startswith("python evaluate.py --predictions") and "--out" not in cmd:
            preds = Path(re.search(r"--predictions (\S+)", cmd)[1])
            if not preds.is_absolute():        # <stem>_metrics[_<settings>].json beside it
                out.add(str(preds.with_name(preds.stem + "_metrics.json")))
                out.add(str(preds.with_name(preds.stem + "_metrics_authors.json")))
    return sorted(out)


def _ignored(paths) -> set[str]:
    p = subprocess.run(["git", "check-ignore", "--no-index", "--stdin"], cwd=REPO,
                       input="\n".join(paths) + "\n", capture_output=True, text=True, timeout=60)
    assert p.returncode in (0, 1), p.stderr
    return set(p.stdout.split())


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(),
                    reason="not a git checkout")
def test_what_the_usage_commands_write_is_ignored():
    paths = written_paths(_usage_commands())
    # the README's outputs as they read today (the parsing itself is checked here)
    for p in ("x.png", "exported/", "onnx/", "003000_plan.png", "raw.npz", "runs/syn/",
              "runs/authors/", "runs/sim/", "cache/sim/", "runs/syn/eval/", "preds_metrics.json"):
        assert p in paths, (p, paths)
    files = [p + "file" if p.endswith("/") else p for p in paths]
    assert set(files) <= _ignored(files), sorted(set(files) - _ignored(files))
    # and nothing of the project's own: the ONNX package, the pictures of the docs
    own = ["mtgrasp_jax/onnx/export.py", "mtgrasp_jax/onnx/new_module.py",
           "docs/images/synthetic_example.png", "docs/images/x.png", "tests/data/x.png",
           "mtgrasp_jax/export.py"]
    assert not _ignored(own)
