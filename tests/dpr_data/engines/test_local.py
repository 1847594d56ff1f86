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
    import multiprocessing.forkserver, os, signal, sys
    import dpr_data
    from dpr_data.engines.local import preload, process_context, worker_pool

    def report(_):
        return ("colorsys" in sys.modules, os.getppid(), os.environ.get("DPR_TEST_LATE"),
                "DPR_TEST_GONE" in os.environ, dpr_data.__file__)

    def sigint(q):  # a bare process of the context: no pool initializer between the fork and this
        q.put(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)

    if __name__ == "__main__":  # (a worker imports this file too, as __mp_main__)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever ran this test
        os.environ["DPR_TEST_GONE"] = "1"
        preload("colorsys", "no_such_module_here", "broken_on_import")  # the last raises RuntimeError
        with worker_pool(1) as pool:
            first = pool.submit(report, 0).result()
        server = multiprocessing.forkserver._forkserver._forkserver_pid
        os.environ["DPR_TEST_LATE"] = "yes"  # changed after the server started: the next pool's workers see it
        del os.environ["DPR_TEST_GONE"]
        with worker_pool(2) as pool:
            later = list(pool.map(report, range(2)))
        ctx = process_context()
        q = ctx.Queue()
        p = ctx.Process(target=sigint, args=(q,))
        p.start()
        ignored = q.get(timeout=60)
        p.join()
        print(first[0], first[1] == server, first[1] != os.getpid(), ignored, later[0][2:4], later[1][2:4],
              multiprocessing.forkserver._forkserver._forkserver_pid == server, first[4] == dpr_data.__file__)
""")


def test_workers_fork_from_one_forkserver_with_the_preload_and_take_the_current_environment(tmp_path):
    script = tmp_path / "script" / "fs.py"
    script.parent.mkdir()
    script.write_text(FORKSERVER)
    (tmp_path / "script" / "broken_on_import.py").write_text("raise RuntimeError('broken')\n")
    # a decoy package in the working directory: the server must import the caller's, by the caller's sys.path
    (tmp_path / "cwd" / "dpr_data").mkdir(parents=True)
    (tmp_path / "cwd" / "dpr_data" / "__init__.py").write_text("raise SystemExit('the decoy was imported')\n")
    out = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=180, cwd=tmp_path / "cwd")
    # preloaded (a module that cannot be imported, however it fails, does not end the server), forked by the
    # server (not this process), SIGINT ignored from a worker's first instruction, the later pool's workers see
    # the environment as it is now, the same server forked every pool, and it imported the caller's dpr_data
    assert out.stdout.split() == ["True", "True", "True", "True", "('yes',", "False)", "('yes',", "False)", "True",
                                  "True"], (out.stdout, out.stderr)


def _setup(fail: bool) -> None:
    if fail:
        raise ValueError("no such control mode: pd_nothing")


def _unit(x: int) -> int:
    return 2 * x


def test_an_initializer_error_comes_back_from_every_unit_as_its_own_and_a_later_pool_starts_clean():
    import pytest

    from dpr_data.engines import task_pool

    with task_pool("local", 2, initializer=_setup, initargs=(True,)) as pool:
        futures = [pool.submit(_unit, x) for x in range(4)]
        for f in futures:  # the message kept (concurrent.futures alone would give BrokenProcessPool without it)
            with pytest.raises(ValueError, match="no such control mode: pd_nothing"):
                f.result(timeout=60)
    with task_pool("local", 2, initializer=_setup, initargs=(False,)) as pool:
        assert [f.result(timeout=60) for f in [pool.submit(_unit, x) for x in range(4)]] == [0, 2, 4, 6]


def _setup_reported(error: str) -> None:
    from dpr_data.engines.local import startup_errors
    from dpr_data.errors import ConfigError, SourceError

    with startup_errors("PickCube-v1", ConfigError):
        if error == "runtime":
            raise RuntimeError("\n  Vulkan device lost\nsecond line of a driver's message")
        if error == "bare":
            raise RuntimeError()
        raise SourceError("demos/manifest.json: not JSON")


def test_startup_errors_make_any_start_up_failure_one_line_and_keep_ours_as_they_are():
    import pytest

    from dpr_data.engines.local import worker_pool
    from dpr_data.errors import ConfigError, SourceError

    with worker_pool(1, initializer=_setup_reported, initargs=("runtime",)) as pool:
        with pytest.raises(ConfigError, match=r"^PickCube-v1: RuntimeError: Vulkan device lost") as e:
            pool.submit(_unit, 1).result(timeout=60)
    assert "\n" not in str(e.value)  # the first line of a many-line message
    with worker_pool(1, initializer=_setup_reported, initargs=("bare",)) as pool:
        with pytest.raises(ConfigError, match=r"^PickCube-v1: RuntimeError$"):
            pool.submit(_unit, 1).result(timeout=60)
    with worker_pool(1, initializer=_setup_reported, initargs=("ours",)) as pool:
        with pytest.raises(SourceError, match=r"^demos/manifest.json: not JSON$"):
            pool.submit(_unit, 1).result(timeout=60)
