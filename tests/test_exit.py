"""``probgrasp.cli.exit_now``: the command's end skips the interpreter's teardown, never its
output, its exit status, its ``atexit`` handlers or a thread that is still working."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=120)


def test_status_output_and_atexit_handlers_survive_the_fast_exit():
    r = _run("""
        import atexit, sys
        from probgrasp.cli import exit_now
        atexit.register(lambda: print("handler ran"))
        print("buffered", end="")
        sys.stderr.write("on stderr")
        exit_now(3)
    """)
    assert r.returncode == 3
    assert r.stdout.startswith("buffered") and "handler ran" in r.stdout
    assert r.stderr == "on stderr"


def test_a_working_thread_is_waited_for(tmp_path):
    done = tmp_path / "done"
    r = _run(f"""
        import threading, time
        from probgrasp.cli import exit_now
        def work():
            time.sleep(0.5)
            open({str(done)!r}, "w").write("written")
        threading.Thread(target=work).start()
        exit_now(0)
    """)
    assert r.returncode == 0, r.stderr
    assert done.read_text() == "written"
