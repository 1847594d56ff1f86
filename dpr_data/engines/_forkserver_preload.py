"""Imported by the forkserver of engines.local when it starts: each module named in $DPR_FORKSERVER_PRELOAD
(comma-separated), best effort. A module that fails to import here, however it fails, is left to the worker
that needs it, which imports it itself and reports the error as its own (multiprocessing's forkserver catches
only ImportError: any other error would end the server and every pool after it)."""

import os

for _name in filter(None, os.environ.get("DPR_FORKSERVER_PRELOAD", "").split(",")):
    try:
        __import__(_name)
    except BaseException:  # noqa: BLE001, S110 - see the module doc
        pass
