"""The ``diffwmr`` command run in-process, as the tests call it: its exit code and what it
printed, and the check of a one-line usage error (exit 2)."""

import contextlib
import io

import diffwmr_cli as cli


def run(argv):
    """``(exit code, stdout, stderr)`` of ``diffwmr ARGV``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def one_line_error(argv, match):
    """``diffwmr ARGV``'s stderr, asserting exit 2, one line, holding ``match``."""
    code, _, err = run(argv)
    assert code == 2 and err.count("\n") == 1, err
    assert match in err, err
    return err
