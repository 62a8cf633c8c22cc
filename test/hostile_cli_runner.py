"""Runs `ninode` subcommands in one process, each under a time limit, and writes one JSON line per case.

    python hostile_cli_runner.py CASES.json RESULTS.jsonl

CASES.json: [{"name": ..., "argv": [...], "limit_s": 20}, ...]. Each result: name, rc (the exit status, or None),
escaped (the exception type that escaped `main`, i.e. what a user would see as a traceback), stderr (last 400
characters), seconds. A case that runs past its limit is ended by SIGALRM and reported with escaped='Timeout'.
"""
import contextlib
import io
import json
import signal
import sys
import time


class Timeout(Exception):
    pass


def on_alarm(signum, frame):
    raise Timeout()


def main() -> int:
    from ninode_ros import cli
    cases = json.loads(open(sys.argv[1]).read())
    signal.signal(signal.SIGALRM, on_alarm)
    with open(sys.argv[2], 'w') as out:
        for case in cases:
            stderr, stdout = io.StringIO(), io.StringIO()
            rc, escaped = None, None
            start = time.monotonic()
            signal.setitimer(signal.ITIMER_REAL, case.get('limit_s', 20))
            try:
                with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(stdout):
                    rc = cli.main(case['argv'])
            except SystemExit as e:       # argparse refusals
                rc = e.code if isinstance(e.code, int) else 2
            except BaseException as e:    # noqa: BLE001 -- what escapes main is what the test counts
                escaped = type(e).__name__
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            out.write(json.dumps({'name': case['name'], 'rc': rc, 'escaped': escaped,
                                  'stderr': stderr.getvalue()[-400:], 'seconds': time.monotonic() - start}) + '\n')
            out.flush()
    return 0


if __name__ == '__main__':
    sys.exit(main())
