"""The recorder alternative measured by ``python -m benchmarks``: the MCAP writer in a process
of its own, fed by a multiprocessing queue.

In a module of its own, importable by name: a spawned child cannot find a function defined
in ``benchmarks/__main__.py`` (multiprocessing does not re-import a package's ``__main__``
in the child, so ``__main__._writer_process`` is not there).
"""

from __future__ import annotations


def writer_process(q, path: str) -> None:
    from rpmctl.recorder import Recorder

    rec = Recorder(path)
    try:
        while True:
            item = q.get()
            if item is None:
                break
            rec._write(item)
    finally:
        rec.close()
