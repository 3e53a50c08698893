"""Train the multi-task network.

    python train.py --config=configs/synthetic.py --workdir=runs/synthetic
    python train.py --config=configs/vmrd.py --config.data.root=/data/VMRD --workdir=runs/vmrd

Dotted overrides work on every config field (--config.train.lr=0.002). Rerunning on an
existing workdir resumes from its latest checkpoint (from the newest one that restores, when a
file of the latest is truncated or corrupted: one line names the step and why).

Several processes (docs/distributed.md): every host runs the same command with
``--distributed`` (SLURM, Open MPI, Cloud TPU, GKE: the layout is detected) or with
``--coordinator=HOST:PORT --num-processes=N --process-id=I``; train.batch_size is the global
batch, split over all devices of all processes.

Exit status: 0 when training ends; 2 for a bad argument or bad input (one line on stderr naming
the file, the field or the flag), checked before the slow work where it can be: the config's
values (``training/config_check.py``) and a synthetic ``data.root`` that does not exist outside
``cache/`` are refused before the data is read or anything is written; 3 when the loss becomes
non-finite.
"""

import difflib
import os
import sys
from pathlib import Path

from absl import app, flags, logging
from ml_collections import ConfigDict, config_flags

DEFAULT_CONFIG = "configs/synthetic.py"
_CONFIG = config_flags.DEFINE_config_file("config", DEFAULT_CONFIG, "Experiment config.")
_WORKDIR = flags.DEFINE_string("workdir", "runs/synthetic", "Checkpoints, logs and config.")
_DISTRIBUTED = flags.DEFINE_bool(
    "distributed", False, "Start jax.distributed, the process layout detected from the cluster "
    "(SLURM, Open MPI, Cloud TPU, GKE).")
_COORDINATOR = flags.DEFINE_string(
    "coordinator", None, "HOST:PORT of process 0's coordinator (with --num-processes and "
    "--process-id; for clusters --distributed does not detect).")
_NUM_PROCESSES = flags.DEFINE_integer("num-processes", None, "Processes of the run (with "
                                      "--coordinator).")
_PROCESS_ID = flags.DEFINE_integer("process-id", None, "This process's index, 0 .. N-1 (with "
                                   "--coordinator).")
HELP_FLAGS = ("-h", "--help", "-?", "--helpshort", "--helpfull", "-helpfull", "-help")


class UsageError(Exception):
    """Bad arguments or input: the message is the one line train.py prints."""


def fail(message: str, status: int = 2):
    """Print the one error line and exit; what third-party threads report while the process
    ends (orbax's abandoned reads of a checkpoint that did not fit) is not printed after it."""
    from mtgrasp_jax.train_state.checkpoint import quiet_third_party_errors

    quiet_third_party_errors()
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(status)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def config_args(argv):
    """(the --config value, the names of the --config.FIELD overrides) in ``argv``."""
    spec, fields = DEFAULT_CONFIG, []
    i = 1
    while i < len(argv):
        arg = argv[i]
        if arg == "--":
            break
        name, eq, value = arg.lstrip("-").partition("=")
        if arg.startswith("-") and name == "config":
            if eq:
                spec = value
            elif i + 1 < len(argv):
                spec, i = argv[i + 1], i + 1
        elif arg.startswith("-") and name.startswith("config."):
            fields.append(name)
        i += 1
    return spec, fields


def load_config_file(spec: str) -> ConfigDict:
    """``get_config()`` of the config file ``spec`` (``path[:argument]``, as config_flags reads
    it, ``mtgrasp_jax/config_file.py``); ``UsageError`` naming the file (and line) when it
    cannot."""
    from mtgrasp_jax.config_file import ConfigFileError
    from mtgrasp_jax.config_file import load_config_file as load

    path, _, arg = spec.partition(":")
    try:
        return load(path, arg or None, flag=f"--config={spec}")
    except ConfigFileError as e:
        raise UsageError(str(e)) from None


def field_problem(config: ConfigDict, name: str) -> str | None:
    """Why the override ``--NAME`` (``config.a.b``) names no field of ``config``, or None."""
    node, parts = config, name.split(".")[1:]
    for k, part in enumerate(parts):
        if "[" in part:          # an index into a sequence: config_flags checks it
            return None
        where = "config." + ".".join(parts[:k]) if k else "config"
        if not isinstance(node, ConfigDict):
            return f"--{name}: {where} is a {type(node).__name__}, not a group of fields"
        if part not in node:
            close = difflib.get_close_matches(part, [str(key) for key in node.keys()], n=1)
            hint = f"; did you mean {where}.{close[0]}?" if close else ""
            return f"--{name}: no such config field ({where} has no {part!r}{hint})"
        node = node[part]
    return None


def parse_flags(argv):
    """absl's flag parsing, with every problem turned into one line and exit status 2."""
    help_asked = any(a in HELP_FLAGS for a in argv[1:])
    try:
        if not help_asked:
            spec, fields = config_args(argv)
            config = load_config_file(spec)
            for name in fields:
                if (problem := field_problem(config, name)) is not None:
                    raise UsageError(problem)
        try:
            rest = flags.FLAGS(argv)
        except SystemExit:
            if help_asked:    # absl's help flags exit with status 1
                sys.exit(0)
            raise
        except flags.Error as e:
            raise UsageError(_first_line(e)) from None
        except Exception as e:  # a flag value config_flags could not apply
            raise UsageError(f"{type(e).__name__}: {_first_line(e)}") from None
        if len(rest) > 1:
            raise UsageError(f"unexpected argument {rest[1]!r} (train.py takes --config=FILE, "
                             "--config.FIELD=VALUE, --workdir=DIR and the --distributed "
                             "flags)")
        if (problem := config_values_problem(_CONFIG.value)) is not None:
            raise UsageError(problem)
    except UsageError as e:
        fail(str(e))
    return rest


def config_values_problem(config) -> str | None:
    """The first config value that cannot train (``training/config_check.py``), or a
    ``data.root`` the built-in scenes would be generated into by mistake
    (``data/sources.synthetic_root_problem``), or None. Nothing is read or written."""
    from mtgrasp_jax.data.sources import synthetic_root_problem
    from mtgrasp_jax.training.config_check import config_problem

    return config_problem(config) or synthetic_root_problem(config)


def check_workdir(workdir: str) -> None:
    """``UsageError`` when ``--workdir`` cannot be a training workdir, or holds a run whose
    ``config.json`` today's code cannot read."""
    from mtgrasp_jax.defaults import load_saved_config

    flag = f"--workdir={workdir}"
    if not workdir:
        raise UsageError("--workdir is empty")
    path = Path(workdir)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag}: is a file, not a folder")
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{flag}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK) and not path.exists():
                raise UsageError(f"{flag}: cannot create it in {parent} (permission denied)")
            break
    if (path / "config.json").exists():
        try:
            load_saved_config(path)
        except (OSError, ValueError) as e:
            raise UsageError(f"{_first_line(e)} (the run in {flag}; use a new --workdir)"
                             ) from None


def main(argv):
    del argv  # parse_flags refuses extra arguments
    logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
    from mtgrasp_jax import distributed
    from mtgrasp_jax.data.sources import DataRootError, dataset_root
    from mtgrasp_jax.data.vmrd import VMRDFormatError

    config, workdir = _CONFIG.value, _WORKDIR.value
    try:
        distributed.start(_DISTRIBUTED.value, _COORDINATOR.value, _NUM_PROCESSES.value,
                          _PROCESS_ID.value)
    except distributed.DistributedError as e:
        fail(str(e))
    try:
        check_workdir(workdir)
        # a VMRD root is checked; the synthetic scenes are made once, by process 0
        if distributed.is_primary():
            dataset_root(config)
        distributed.barrier("mtgrasp_dataset_ready")
        if not distributed.is_primary():
            dataset_root(config)
    except (UsageError, DataRootError) as e:
        fail(str(e))
    except (OSError, ValueError) as e:
        fail(_first_line(e))

    from mtgrasp_jax.training.loop import NonFiniteLossError, train

    try:
        train(config, workdir)
    except DataRootError as e:
        fail(str(e))
    except NonFiniteLossError as e:
        fail(str(e), status=3)
    except VMRDFormatError as e:
        fail(f"{e} (list every problem with `python -m mtgrasp_jax.data.vmrd check "
             f"{config.data.root}`; --config.data.strict=False skips such images)")
    except (OSError, ValueError) as e:
        fail(_first_line(e))


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
