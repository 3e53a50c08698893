"""No command's output replaces a user's work or another command's results (issue 40).

``python -m mtgrasp_jax.export``, ``python -m mtgrasp_jax.onnx_export`` and ``evaluate.py``
write a folder that is new or one the same command made before (its own marker), replaced whole
by an atomic swap; a training workdir, a dataset root or a folder with other content is refused
in one line, before any work, and left as it was. Evaluations of other sources, protocols or
settings write where they cannot replace each other's results.
"""

import hashlib
import json
import shutil
import sys
from pathlib import Path

import pytest

from mtgrasp_jax import onnx_export
from mtgrasp_jax.atomic import OutputFolderChanged, atomic_output_folder, output_folder_problem
from mtgrasp_jax.export import EXPORT_FILES, export_folder_problem
from mtgrasp_jax.export import main as export_main
from mtgrasp_jax.onnx.export import FORMAT as ONNX_FORMAT
from mtgrasp_jax.onnx.export import GRAPH_NAMES, onnx_folder_problem
from mtgrasp_jax.runtime.exported import FORMAT as EXPORT_FORMAT

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import evaluate  # noqa: E402

MAINS = {"export": export_main, "onnx_export": onnx_export.main}


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder``: relative path -> sha256 of a file's bytes, or "dir"."""
    out = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        out[key] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def fake_export(folder: Path, fmt: str, names) -> Path:
    """A folder holding ``metadata.json`` of format ``fmt`` and the (empty) files ``names``."""
    folder.mkdir(parents=True)
    (folder / "metadata.json").write_text(json.dumps({"format": fmt}))
    for n in names:
        (folder / n).write_bytes(b"")
    return folder


@pytest.fixture()
def workdir_copy(tiny_workdir, tmp_path):
    return Path(shutil.copytree(tiny_workdir, tmp_path / "W"))


# -- the data-loss chain of the issue ----------------------------------------------------------


def test_exports_onto_a_workdir_are_refused_and_leave_it_intact(workdir_copy, capsys):
    """onnx_export --out W, then export --out W (which once left W with only the export's three
    files): both refused in one line before any work, W byte for byte as it was; so are its
    checkpoints folder and a new folder inside it."""
    w = workdir_copy
    before = snapshot(w)
    for command in ("onnx_export", "export"):
        assert MAINS[command](["--ckpt", str(w), "--out", str(w)]) == 2
        line = one_line(capsys)
        assert line.startswith(f"error: --out {w}: a training workdir (it holds config.json)"), (
            command, line)
        assert snapshot(w) == before, command
    # what the ONNX export used to leave in W: W is still a workdir, and still refused
    (w / "metadata.json").write_text(json.dumps({"format": ONNX_FORMAT}))
    for command in ("export", "onnx_export"):
        assert MAINS[command](["--ckpt", str(w), "--out", str(w)]) == 2
        assert "a training workdir" in one_line(capsys)
    (w / "metadata.json").unlink()
    for out in (w / "checkpoints", w / "checkpoints" / "new"):
        for command in MAINS:
            assert MAINS[command](["--ckpt", str(w), "--out", str(out)]) == 2
            one_line(capsys)
    assert snapshot(w) == before
    assert [p.name for p in w.parent.iterdir()] == ["W"]   # no temporary left beside it


@pytest.mark.parametrize("command", sorted(MAINS))
def test_other_folders_are_refused_and_left_alone(command, workdir_copy, tiny_root, tmp_path,
                                                  capsys):
    """A dataset root, a folder with the user's files, and the other export's folder."""
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "keep.txt").write_text("mine")
    other_fmt, other_names = ((ONNX_FORMAT, [f"{n}.onnx" for n in GRAPH_NAMES[:3]])
                              if command == "export" else (EXPORT_FORMAT, EXPORT_FILES[1:]))
    other = fake_export(tmp_path / "other", other_fmt, other_names)
    cases = {tiny_root: "a dataset root (it holds ImageSets)",
             notes: "a folder that is not an earlier ",
             other: f"its metadata.json is of format {other_fmt!r}"}
    for out, message in cases.items():
        before = snapshot(out)
        assert MAINS[command](["--ckpt", str(workdir_copy), "--out", str(out)]) == 2
        line = one_line(capsys)
        assert line.startswith(f"error: --out {out}: ") and message in line, line
        assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["W", "notes", "other"]


def test_an_earlier_export_with_a_file_of_the_users_is_refused(tmp_path):
    exp = fake_export(tmp_path / "e", EXPORT_FORMAT, EXPORT_FILES[1:])
    onx = fake_export(tmp_path / "o", ONNX_FORMAT, [f"{n}.onnx" for n in GRAPH_NAMES])
    assert export_folder_problem(exp) is None and onnx_folder_problem(onx) is None
    (exp / "README.txt").write_text("mine")
    (onx / "README.txt").write_text("mine")
    assert "(it holds README.txt, which the export does not write)" in export_folder_problem(exp)
    assert "(it holds README.txt, which the ONNX export does not write)" in (
        onnx_folder_problem(onx))
    (exp / "metadata.json").write_text("[1, 2]")   # JSON, but not an export's metadata
    assert "its metadata.json is not one the export writes" in export_folder_problem(exp)


@pytest.mark.parametrize("command", sorted(MAINS))
def test_reexport_replaces_the_folder_the_command_made(command, tiny_workdir, tmp_path,
                                                       capsys):
    """The second export into the same folder succeeds and replaces it whole (the metadata is
    rewritten); nothing is left beside it."""
    out = tmp_path / "out"
    assert MAINS[command](["--ckpt", str(tiny_workdir), "--out", str(out)]) == 0
    files = sorted(p.name for p in out.iterdir())
    meta = json.loads((out / "metadata.json").read_text())
    meta["checkpoint"] = "an older export"
    (out / "metadata.json").write_text(json.dumps(meta))
    assert MAINS[command](["--ckpt", str(tiny_workdir), "--out", str(out)]) == 0, (
        capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == files
    again = json.loads((out / "metadata.json").read_text())
    assert again["checkpoint"] == str(tiny_workdir.absolute())
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_file_added_while_the_work_ran_is_kept(tmp_path):
    """The rule is asked again just before the swap: a file the user put into the folder
    meanwhile makes the swap fail (one line), and the folder keeps it."""
    out = fake_export(tmp_path / "e", EXPORT_FORMAT, EXPORT_FILES[1:])
    with pytest.raises(OutputFolderChanged, match="it holds mine.txt"):  # noqa: PT012
        with atomic_output_folder(out, lambda: export_folder_problem(out, flag=None)) as tmp:
            (tmp / "metadata.json").write_text(json.dumps({"format": EXPORT_FORMAT}))
            (out / "mine.txt").write_text("mine")
    assert (out / "mine.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e"]   # the temporary is gone


def test_the_rule_by_hand(tmp_path):
    """Each refusal of ``atomic.output_folder_problem`` (a marker-less command)."""
    never = lambda p: "no marker"  # noqa: E731
    (tmp_path / "a_file").write_text("")
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "checkpoints").mkdir()
    assert output_folder_problem(tmp_path / "new" / "deeper", never, "x") is None
    assert output_folder_problem(tmp_path / "empty", never, "x") is None
    for path, message in [
            ("", "--out: an empty path"),
            (tmp_path / "link", "is a symbolic link"),
            (tmp_path / "a_file", "is a file, not a folder"),
            (tmp_path / "a_file" / "o", f"{tmp_path / 'a_file'} is a file, not a folder"),
            (tmp_path / "w", "a training workdir (it holds checkpoints)"),
            (str(tmp_path / "w") + "/..", "names no folder of its own"),
            ("/", "names no folder of its own"),
            (str(tmp_path / "x\0y"), "not a usable path"),
            (tmp_path / ("n" * 300), "not a usable path"),
            ("/proc/mtgrasp-x", "cannot create a folder in /proc")]:
        got = output_folder_problem(path, never, "x")
        assert got is not None and message in got, (path, got)
    (tmp_path / "w" / "config.json").write_text("{}")
    got = output_folder_problem(tmp_path / "w" / "checkpoints" / "9", never, "x")
    assert "lies inside the checkpoints folder of the training workdir" in got


# -- evaluations ----------------------------------------------------------------------------


def test_evaluations_do_not_overwrite_each_other(tiny, workdir_copy, capsys):
    """evaluate.py --ckpt W, then --predictions W/eval/predictions.json (ours, then authors),
    then --ckpt W --protocol authors: four outputs, none replaced; --out onto another
    evaluation's output is refused; the same --ckpt evaluation again replaces its own folder
    once the folder holds only its files."""
    w = workdir_copy
    assert evaluate.main(["--ckpt", str(w), "--pictures", "1"]) == 0
    assert f"wrote {w / 'eval'}: metrics.json, predictions.json and 1 picture" in (
        capsys.readouterr().out)
    ckpt_eval = snapshot(w / "eval")
    m = json.loads((w / "eval" / "metrics.json").read_text())
    assert m["protocol"] == "ours" and m["evaluation"]["command"] == "evaluate.py --ckpt"
    preds = w / "eval" / "predictions.json"
    written = {}
    for protocol in ("ours", "authors"):
        assert evaluate.main(["--predictions", str(preds), "--data-root", tiny.data.root,
                              "--protocol", protocol]) == 0
        name = "predictions_metrics" + ("_authors" if protocol == "authors" else "") + ".json"
        assert f"wrote {w / 'eval' / name}" in capsys.readouterr().out
        written[protocol] = w / "eval" / name
        assert json.loads(written[protocol].read_text())["protocol"] == protocol
    assert evaluate.main(["--ckpt", str(w), "--pictures", "0", "--protocol", "authors"]) == 0
    assert f"wrote {w / 'eval_authors'}:" in capsys.readouterr().out
    # the checkpoint's evaluation is untouched by all three
    assert {k: v for k, v in snapshot(w / "eval").items()
            if not k.startswith("predictions_metrics")} == ckpt_eval
    assert json.loads((w / "eval_authors" / "metrics.json").read_text())["protocol"] == "authors"

    before = snapshot(w)
    refusals = [
        (["--predictions", str(preds), "--data-root", tiny.data.root, "--out",
          str(w / "eval" / "metrics.json")], "a file that evaluate.py --predictions did not "
                                             "write"),
        (["--predictions", str(preds), "--data-root", tiny.data.root, "--out",
          str(written["ours"]), "--protocol", "authors"],
         "holds another evaluation's metrics (its protocol is ours, this one's authors)"),
        (["--predictions", str(preds), "--data-root", tiny.data.root, "--out", str(preds)],
         "a file that evaluate.py --predictions did not write"),
        (["--ckpt", str(w), "--out", str(w / "eval_authors")],
         "holds another evaluation (its protocol is authors, this one's ours)"),
        (["--ckpt", str(w), "--step", "2", "--out", str(w / "eval")],
         f"error: --out {w / 'eval'}: holds predictions_metrics.json and 1 more, which "
         "evaluate.py --ckpt does not write; move them away, or name another folder for this "
         "evaluation with --out"),
        (["--ckpt", str(w), "--step", "2", "--out", str(w / "eval_authors")],
         "holds another evaluation (its step is the latest, this one's 2)"),
        (["--ckpt", str(w), "--out", str(w)], "a training workdir (it holds config.json)"),
        (["--ckpt", str(w), "--out", tiny.data.root], "a dataset root (it holds ImageSets)"),
        (["--ckpt", str(w), "--out", str(w / "m.json")], "names the folder"),
        # the scored predictions sit in W/eval: the re-run refuses rather than delete them
        (["--ckpt", str(w)], f"error: {w / 'eval'}: holds predictions_metrics.json and 1 "
                             "more, which evaluate.py --ckpt does not write; move them away"),
    ]
    for args, message in refusals:
        assert evaluate.main(args) == 2, args
        line = one_line(capsys)
        assert message in line, (args, line)
        assert snapshot(w) == before, args

    for path in written.values():
        path.rename(w / path.name)
    assert evaluate.main(["--ckpt", str(w), "--pictures", "0"]) == 0   # its own folder again
    assert sorted(p.name for p in (w / "eval").iterdir()) == ["metrics.json",
                                                               "predictions.json"]
    assert not [p for p in w.iterdir() if p.name.startswith(".")]   # no temporary left


# -- malformed output options of the four command lines -------------------------------------


def tree_state(root: Path) -> dict:
    """Every entry under ``root`` (links not followed, special files not read): relative path
    -> what it is (a file's sha256, "dir", "link -> target", "special")."""
    import os
    import stat

    out = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder) / name
            st = os.lstat(p)
            key = str(p.relative_to(root))
            if stat.S_ISLNK(st.st_mode):
                out[key] = f"link -> {os.readlink(p)}"
            elif stat.S_ISDIR(st.st_mode):
                out[key] = "dir"
            elif stat.S_ISREG(st.st_mode):
                out[key] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[key] = "special"
    return out


def _fuzz_tree(t: Path) -> dict:
    """The inputs and the odd outputs the fuzz cases name, under ``t``."""
    import os

    w = t / "w"   # a training workdir as far as the argument checks go
    (w / "checkpoints" / "4").mkdir(parents=True)
    (w / "config.json").write_text("{}")
    (t / "data" / "ImageSets" / "Main").mkdir(parents=True)
    (t / "a_file").write_text("x")
    (t / "notes").mkdir()
    (t / "notes" / "keep.txt").write_text("mine")
    (t / "hidden").mkdir()
    (t / "hidden" / ".keep").write_text("")
    (t / "empty").mkdir()
    (t / "link").symlink_to(t / "empty")
    (t / "broken").symlink_to(t / "nowhere")
    os.mkfifo(t / "fifo")
    (t / "with_fifo").mkdir()
    os.mkfifo(t / "with_fifo" / "metadata.json")
    for name, text in (("garbage", "{nope"), ("a_list", "[1, 2]"),
                       ("huge", json.dumps({"format": EXPORT_FORMAT, "pad": "x" * 2**21}))):
        (t / f"meta_{name}").mkdir()
        (t / f"meta_{name}" / "metadata.json").write_text(text)
    (t / "meta_dir" / "metadata.json").mkdir(parents=True)
    fake_export(t / "jax_export", EXPORT_FORMAT, EXPORT_FILES[1:])
    (t / "jax_export" / "extra.txt").write_text("mine")
    fake_export(t / "onnx_export", ONNX_FORMAT, [f"{n}.onnx" for n in GRAPH_NAMES[:3]])
    (t / "onnx_export" / "sub").mkdir()
    other = {"command": "evaluate.py --ckpt", "checkpoint": "../w", "step": "latest",
             "split": "test", "data_root": None, "protocol": "authors",
             "relation_score_threshold": 0.5, "pictures": []}
    (t / "other_eval").mkdir()
    (t / "other_eval" / "metrics.json").write_text(json.dumps({"evaluation": other}))
    (t / "legacy_eval").mkdir()
    (t / "legacy_eval" / "metrics.json").write_text(json.dumps({"protocol": "ours"}))
    (t / "list_eval").mkdir()
    (t / "list_eval" / "metrics.json").write_text("[]")
    (t / "preds.json").write_text("{}")
    scored = {"command": "evaluate.py --predictions", "predictions": "preds.json",
              "data_root": str(t / "data"), "split": "test", "classes": "vmrd",
              "protocol": "authors", "relation_score_threshold": 0.5}
    (t / "scored.json").write_text(json.dumps({"evaluation": scored}))
    (t / "ckpt_metrics.json").write_text(json.dumps({"evaluation": other}))
    (t / "plain.json").write_text('{"a": 1}')
    return {"w": w}


GENERIC_OUTS = ["", ".", "..", "/", "/proc", "/proc/mtgrasp-x", "/dev/null", "a_file",
                "a_file/sub", "link", "broken", "fifo", "fifo/x", "x\0y", "n" * 300,
                "/".join(["d" * 200] * 30), "broken/sub", "link/../notes", "w", "w/", "w/.",
                "w/../w", "w/checkpoints",
                "w/checkpoints/new", "w/checkpoints/4", "w/config.json", "data", "data/ImageSets",
                "notes", "hidden", "with_fifo"]
FOLDER_OUTS = ["meta_garbage", "meta_a_list", "meta_huge", "meta_dir", "jax_export",
               "onnx_export", "other_eval", "legacy_eval", "list_eval"]
CKPT_OUTS = ["m.json", "M.JSON", "w/eval.json"]
FILE_OUTS = ["", "/", "/proc/x.json", "/dev/null", "a_file/m.json", "fifo", "fifo/m.json",
             "x\0y.json", "n" * 300 + ".json", "/".join(["d" * 200] * 30) + ".json", "notes",
             "notes/", "preds.json", "link", "scored.json", "ckpt_metrics.json", "plain.json",
             "w/config.json", "broken/m.json"]
FUZZ = ([("export", o) for o in GENERIC_OUTS + FOLDER_OUTS]
        + [("onnx_export", o) for o in GENERIC_OUTS + FOLDER_OUTS]
        + [("evaluate --ckpt", o) for o in GENERIC_OUTS + FOLDER_OUTS + CKPT_OUTS]
        + [("evaluate --predictions", o) for o in FILE_OUTS])


def test_malformed_outputs_are_refused_in_one_line_and_leave_nothing(tmp_path, monkeypatch,
                                                                     capsys):
    """Every case: exit status 2, one ``error:`` line and no traceback, nothing written,
    changed or left behind anywhere under the tree (``FUZZ``: the cases and their counts are
    in the module; relative paths are under the tree)."""
    t = tmp_path / "t"
    t.mkdir()
    _fuzz_tree(t)
    monkeypatch.chdir(t)
    before = tree_state(t)
    counts: dict[str, int] = {}
    for command, out in FUZZ:
        if command in MAINS:
            args = ["--ckpt", "w", "--out", out]
            run = lambda a=args, c=command: MAINS[c](a)  # noqa: E731
        elif command == "evaluate --ckpt":
            run = lambda o=out: evaluate.main(["--ckpt", "w", "--out", o])  # noqa: E731
        else:
            run = lambda o=out: evaluate.main(  # noqa: E731
                ["--predictions", "preds.json", "--data-root", "data", "--out", o])
        assert run() == 2, (command, out, capsys.readouterr())
        err = capsys.readouterr().err
        assert "Traceback" not in err and len(err.splitlines()) == 1, (command, out, err)
        assert err.startswith("error: --out"), (command, out, err)   # refused for --out
        assert tree_state(t) == before, (command, out)
        counts[command] = counts.get(command, 0) + 1
    assert counts == {"export": 40, "onnx_export": 40, "evaluate --ckpt": 43,
                      "evaluate --predictions": 19}
