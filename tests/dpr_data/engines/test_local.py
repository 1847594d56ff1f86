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


FORKSERVER = textwrap.dedent("""
    import multiprocessing.forkserver, os, sys
    from dpr_data.engines.local import preload, worker_pool

    def report(_):
        return ("colorsys" in sys.modules, os.getppid(), os.environ.get("DPR_TEST_LATE"),
                "DPR_TEST_GONE" in os.environ)

    if __name__ == "__main__":
        os.environ["DPR_TEST_GONE"] = "1"
        preload("colorsys")  # imported by nothing else
        with worker_pool(1) as pool:
            first = pool.submit(report, 0).result()
        server = multiprocessing.forkserver._forkserver._forkserver_pid
        ignored = int(next(ln for ln in open(f"/proc/{server}/status") if ln.startswith("SigIgn:")).split()[1], 16)
        os.environ["DPR_TEST_LATE"] = "yes"  # changed after the server started: the next pool's workers see it
        del os.environ["DPR_TEST_GONE"]
        with worker_pool(2) as pool:
            later = list(pool.map(report, range(2)))
        print(first[0], first[1] == server, first[1] != os.getpid(), bool(ignored >> 1 & 1), later[0][2:], later[1][2:],
              multiprocessing.forkserver._forkserver._forkserver_pid == server)
""")


def test_workers_fork_from_one_forkserver_with_the_preload_and_take_the_current_environment(tmp_path):
    script = tmp_path / "fs.py"
    script.write_text(FORKSERVER)
    out = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=120)
    # preloaded, forked by the server (not this process), the server ignores SIGINT (bit 2 of SigIgn), the later
    # pool's workers see the environment as it is now, and the same server forked both pools
    assert out.stdout.split() == ["True", "True", "True", "True", "('yes',", "False)", "('yes',", "False)", "True"], \
        (out.stdout, out.stderr)
