"""Run train.py's command-line parsing (``train.parse_flags``: absl, the config file, the
``--config.FIELD`` overrides, ``training/config_check.py`` and the synthetic root check) on
many command lines in one process, without training; print one JSON line per command line:
``{"args", "status" (None: accepted), "errors" (the error lines), "stderr_lines"}``.

    python tests/train_override_fuzz.py CONFIG_FILE CASES_JSON

``CASES_JSON``: a JSON list of argument lists (each follows ``--config=CONFIG_FILE``). Run as
a subprocess by tests/test_train_cli_input.py: a refusal's ``fail`` quiets third-party hooks
of the process it runs in.
"""

import contextlib
import io
import json
import sys
from pathlib import Path

from absl import flags

sys.path[:0] = [str(Path(__file__).resolve().parents[1])]

import train  # noqa: E402


def _reset():
    """Forget the previous command line: its parsed values and config_flags' override flags
    (defined anew for each command line)."""
    for name in [n for n in list(flags.FLAGS) if n.startswith("config.")]:
        delattr(flags.FLAGS, name)
    flags.FLAGS.unparse_flags()


def main():
    config, cases = sys.argv[1], json.loads(Path(sys.argv[2]).read_text())
    for args in cases:
        argv = ["train.py", f"--config={config}", *args]
        sys.argv = argv                  # config_flags reads its overrides from sys.argv
        _reset()
        err = io.StringIO()
        status = None
        with contextlib.redirect_stderr(err):
            try:
                train.parse_flags(argv)
            except SystemExit as e:
                status = e.code
        lines = err.getvalue().splitlines()
        print(json.dumps({"args": args, "status": status, "stderr_lines": len(lines),
                          "errors": [ln for ln in lines if ln.startswith("error: ")]}),
              file=sys.__stdout__, flush=True)


if __name__ == "__main__":
    main()
