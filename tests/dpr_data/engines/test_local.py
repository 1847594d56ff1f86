"""dpr_data.engines.local: a Ctrl-C that lands while the workers are being started is not lost."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from concurrent.futures import ProcessPoolExecutor
    from dpr_data.engines.local import worker_pool

    launch = ProcessPoolExecutor._launch_processes

    def interrupted_launch(self):  # the Ctrl-C arrives mid-launch, between two worker starts
        launch(self)
        os.kill(os.getpid(), signal.SIGINT)

    ProcessPoolExecutor._launch_processes = interrupted_launch
    try:
        with worker_pool(2):
            print("not interrupted", flush=True)
    except KeyboardInterrupt:
        import multiprocessing
        print("interrupted", len(multiprocessing.active_children()), flush=True)
""")


def test_a_ctrl_c_while_workers_start_is_raised_once_they_have_started_and_they_are_ended():
    signal_default = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler);"
    out = subprocess.run([sys.executable, "-c", signal_default + SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "interrupted 0", (out.stdout, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
