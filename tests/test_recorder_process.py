"""The recorder's writer process: a hard kill, a dead writer, scheduling, start-up, back-pressure."""

import errno
import gc
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

import rpmctl.recorder as R
from rpmctl.logs import LogFile
from rpmctl.recorder import Recorder

ROOT = Path(__file__).resolve().parents[1]


def _loop_values(k):
    return (k, 10.0, 20.0, 0, 0)


def _finished(path: Path, timeout: float = 15.0):
    """Wait until the file has its summary (another process finishes it)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None:
                return summary
        except Exception:
            pass
        assert time.monotonic() < deadline, f"{path} was never finished"
        time.sleep(0.05)


def _gone(pid: int, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/status") as f:
                if "\nState:\tZ" in f.read():
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def test_sigkill_of_the_parent_the_writer_process_finishes_the_file(tmp_path):
    log = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        import rpmctl.recorder as R
        rec = R.Recorder({str(log)!r})
        for k in range(3000):
            rec.record("/loop", k * 1e-3, (k, 10.0, 20.0, 0, 0))
        rec.event(3.0, "info", "the last one")
        print(R._SERVICE.proc.pid, flush=True)
        # the tail of the queue goes by the helper thread after max_age_s: until every record is
        # in the pipe (what the writer then has is the file's; what was still here would be lost)
        deadline = time.monotonic() + 60
        while (rec._q or rec._pending is not None or rec.sent < 3001) and time.monotonic() < deadline:
            time.sleep(0.01)
        print("ready", flush=True)
        time.sleep(120)
    """)
    p = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        writer_pid = int(p.stdout.readline())
        assert p.stdout.readline().strip() == "ready"
    finally:
        p.kill()
        p.wait(10)
    summary = _finished(log)
    assert summary.statistics.message_count == 3001
    lg = LogFile(log)
    assert lg.truncated is None
    assert len(lg.by_topic["/loop"]) == 3000 and len(lg.by_topic["/events"]) == 1
    with open(log, "rb") as f:  # and mcap's own reader reads every message
        assert sum(1 for _ in make_reader(f).iter_messages()) == 3001
    assert _gone(writer_pid), "the writer process outlived its work"


def test_a_writer_that_dies_is_noticed_at_close_and_counts_drops(tmp_path):
    rec = Recorder(tmp_path / "dead.mcap", batch=10)
    for k in range(100):
        rec.record("/loop", k * 1e-3, _loop_values(k))
    rec._svc.proc.kill()
    rec._svc.proc.wait(10)
    for k in range(100, 300):
        rec.record("/loop", k * 1e-3, _loop_values(k))
    assert rec.dropped > 0
    with pytest.raises(RuntimeError, match="writer process .* exited with signal 9"):
        rec.close()
    # the next recorder gets a new writer process
    with Recorder(tmp_path / "next.mcap") as nxt:
        nxt.record("/loop", 0.0, _loop_values(0))
    assert nxt.written == 1 and nxt.dropped == 0


def test_a_write_error_in_the_writer_process_is_raised_at_close(tmp_path):
    rec = Recorder(tmp_path / "bad.mcap")
    rec.record("/loop", 0.0, (object(), 1.0, 2.0, 0, 0))  # picklable, but JSON cannot take it
    rec.record("/loop", 0.001, _loop_values(1))
    with pytest.raises(RuntimeError, match="MCAP recorder failed: TypeError"):
        rec.close()
    assert rec.dropped == 2  # the record that failed and the one after it


def test_a_full_disk_fails_when_the_recorder_opens():
    with pytest.raises(OSError) as err:
        Recorder("/dev/full")
    assert err.value.errno == errno.ENOSPC


def test_the_writer_process_runs_at_normal_scheduling_from_its_start():
    """Spawned from a SCHED_FIFO thread (the daemon's helper threads, the loop thread), the
    writer process is at SCHED_OTHER from its first instruction (its ~0.25 s start-up never
    runs at FIFO), then takes its niceness."""
    box = {}

    def start():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # this thread only
        except (PermissionError, OSError):
            pass
        box["policy"] = os.sched_getscheduler(0)
        svc = box["svc"] = R.WriterService()
        box["child"] = os.sched_getscheduler(svc.proc.pid)  # at once: its interpreter is still starting
        with open(f"/proc/{svc.proc.pid}/sched") as f:
            box["sched"] = f.read()

    t = threading.Thread(target=start)
    t.start()
    t.join()
    svc = box["svc"]
    pid = svc.proc.pid
    try:
        if box["policy"] != os.SCHED_FIFO:
            pytest.skip("cannot set SCHED_FIFO here (not root, no CAP_SYS_NICE)")
        assert box["child"] == os.SCHED_OTHER
        policy = [ln for ln in box["sched"].splitlines() if ln.startswith("policy")]
        assert policy and policy[0].split()[-1] == "0", policy  # 0: SCHED_NORMAL
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # until its start-up has run
            if os.getpriority(os.PRIO_PROCESS, pid) >= R.WRITER_NICE:
                break
            time.sleep(0.05)
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, pid) >= R.WRITER_NICE
    finally:
        svc._ctl.close()  # EOF: it exits
        svc.proc.wait(20)
    assert svc.proc.returncode == 0


def test_the_writer_process_inherits_no_other_descriptor(tmp_path):
    """Like Popen(close_fds=True): an inheritable descriptor of this process (a socket systemd
    passed, say) is not in the writer process; its stdin is /dev/null."""
    r, w = os.pipe()
    os.set_inheritable(w, True)
    svc = R.WriterService()
    try:
        deadline = time.monotonic() + 20
        while os.getpriority(os.PRIO_PROCESS, svc.proc.pid) < R.WRITER_NICE:  # its start-up has run
            assert time.monotonic() < deadline
            time.sleep(0.05)
        fds = {}
        for n in os.listdir(f"/proc/{svc.proc.pid}/fd"):
            try:
                fds[int(n)] = os.readlink(f"/proc/{svc.proc.pid}/fd/{n}")
            except FileNotFoundError:  # (one it closed meanwhile)
                pass
        own = os.readlink(f"/proc/self/fd/{w}")
        assert own not in fds.values(), fds
        assert fds[0] == os.devnull and fds[1] == os.devnull
    finally:
        os.close(r)
        os.close(w)
        svc._ctl.close()
        svc.proc.wait(20)


def test_a_recorder_opens_without_waiting_for_the_writer_process(tmp_path, no_gc_pauses):
    R._SERVICE = None  # a cold start: a new writer process, still importing while the run begins
    t0 = time.perf_counter()
    rec = Recorder(tmp_path / "cold.mcap")
    cold = time.perf_counter() - t0
    for k in range(500):
        rec.record("/loop", k * 1e-3, _loop_values(k))
    t0 = time.perf_counter()
    warm_rec = Recorder(tmp_path / "warm.mcap")
    warm = time.perf_counter() - t0
    rec.close()
    warm_rec.close()
    assert rec.written == 500
    assert cold < 0.2 and warm < 0.2, (cold, warm)


def test_real_time_never_waits_for_a_stalled_writer_and_counts_drops(tmp_path, no_gc_pauses):
    rec = Recorder(tmp_path / "stall.mcap", queue_size=2000)
    pid = rec._svc.proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        n = 60_000  # ~8 MB of records: more than the pipe holds
        t0 = time.perf_counter()
        for k in range(n):
            rec.record("/loop", k * 1e-3, _loop_values(k))
        per = (time.perf_counter() - t0) / n
        waited = rec.waited_s
    finally:
        os.kill(pid, signal.SIGCONT)
    rec.close()
    assert rec.dropped > 0 and rec.written + rec.dropped == n, (rec.written, rec.dropped)
    assert waited == 0.0 and per < 50e-6, (waited, per)


def test_lockstep_waits_for_the_writer_and_loses_nothing(tmp_path):
    rec = Recorder(tmp_path / "bp.mcap", queue_size=2000, backpressure=True)
    pid = rec._svc.proc.pid
    os.kill(pid, signal.SIGSTOP)
    threading.Timer(0.5, os.kill, (pid, signal.SIGCONT)).start()
    n = 60_000
    for k in range(n):
        rec.record("/loop", k * 1e-3, _loop_values(k))
    rec.close()
    assert rec.dropped == 0 and rec.written == n and rec.waited_s > 0.2
    lg = LogFile(tmp_path / "bp.mcap")
    assert [json.loads(m)["cycle"] for _, m in lg.by_topic["/loop"]] == list(range(n))


def test_a_corrupt_frame_fails_that_file_only(tmp_path):
    good = Recorder(tmp_path / "good.mcap")
    bad = Recorder(tmp_path / "bad.mcap")
    good.record("/loop", 0.0, _loop_values(0))
    os.set_blocking(bad._fd, True)
    os.write(bad._fd, R._FRAME.pack(5) + b"\x00\x01\x02\x03\x04")  # not a pickle
    with pytest.raises(RuntimeError, match="MCAP recorder failed: UnpicklingError"):
        bad.close()
    good.record("/loop", 0.001, _loop_values(1))
    good.close()
    assert good.written == 2 and len(LogFile(tmp_path / "good.mcap").by_topic["/loop"]) == 2


def test_the_fast_message_append_writes_the_same_bytes_as_mcaps_add_message():
    """The writer process appends Message records itself (``_message_appender``): the file must
    be byte-for-byte what ``mcap.Writer.add_message`` writes (chunks, indexes, statistics)."""
    import io
    import random

    import numpy as np

    from rpmctl import kinematics as K
    from rpmctl.scene import SceneTap

    g = K.Geometry.from_mm([[0, 250], [433, 0], [433, 500]], [244] * 3, [244] * 3)
    rnd = random.Random(7).random
    items = []
    for k in range(6000):  # several 64 KiB chunks, a scene every 33 records of /task_state
        t = k * 1e-3
        O = (0.22 + 0.05 * rnd(), 0.19 + 0.05 * rnd())
        q = K.inverse(g, np.array(O))
        items += [("/joint_state", t, tuple(q) + (rnd(),) * 3 + (1, 2, 3) + (rnd(),) * 3 + (0x237,) * 3 + (7,)),
                  ("/task_state", t, (O[0], O[1], rnd(), rnd(), 0.5)), ("/loop", t, (k, rnd(), rnd(), 0, 0))]
        if k == 3000:
            items += [(R.EVENTS_TOPIC, t, (2, "half way", "test")), (R._METADATA, 0.0, ("mid", {"a": "1"}))]
    files = []
    for fast in (True, False):
        stream = io.BytesIO()
        stream.close = lambda: None  # keep the bytes readable after finish()
        cfg = {"start_ns": 1_700_000_000_000_000_000, "chunk_size": 64 * 1024, "flush_interval_s": 0.5,
               "version": "test", "metadata": [("rpmctl", {"schema_version": "1"})], "attachments": [],
               "scene": SceneTap(g, start_ns=1_700_000_000_000_000_000), "live": None, "fast": fast}
        w = R._LogWriter(stream, cfg, {})
        assert (w._add != w._library_add) is fast  # this mcap has the state the fast path expects
        for n, item in enumerate(items):
            w.write(item)
            if n == 9000:
                w.flush()  # the 0.5 s chunk flush
        w.finish()
        files.append(stream.getvalue())
    assert files[0] == files[1]
    with io.BytesIO(files[0]) as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.chunk_count > 3 and summary.statistics.message_count == w.written


def test_record_many_writes_what_record_writes(tmp_path):
    start = 1_700_000_000_000_000_000
    a = Recorder(tmp_path / "a.mcap", start_ns=start)
    b = Recorder(tmp_path / "b.mcap", start_ns=start)
    for k in range(1000):
        t = k * 1e-3
        items = (("/task_state", (0.25, 0.25, 0.0, 0.0, 0.5)), ("/loop", _loop_values(k)))
        for topic, values in items:
            a.record(topic, t, values)
        b.record_many(t, items)
        if k == 500:
            a.event(t, "info", "half")
            b.event(t, "info", "half")
    a.close()
    b.close()
    assert a.written == b.written == 2001 and a.dropped == b.dropped == 0
    la, lb = LogFile(tmp_path / "a.mcap"), LogFile(tmp_path / "b.mcap")
    assert la.by_topic == lb.by_topic


def _cycle_items(k, rnd):
    return (("/joint_state", tuple(rnd() for _ in range(12)) + (1, 2, 3, 7)),
            ("/task_state", tuple(rnd() for _ in range(5))), ("/reference", tuple(rnd() for _ in range(6)) + (0, 1)),
            ("/command", tuple(rnd() for _ in range(8)) + (0,)), ("/loop", _loop_values(k)),
            ("/sim/truth", tuple(rnd() for _ in range(4))))


def test_after_a_long_writer_stall_no_record_call_holds_the_loop(tmp_path):
    """A writer stalled for longer than the pipe and the backlog hold (a slow disk: SIGSTOP
    here), then back: the worst single record_many() (the loop's thread, CPU time: robust to
    the machine's load) stays far below the loop's 50 ms stall limit (it pickled the whole
    backlog in one call: 78 ms after 15 s), and the records beyond the backlog bound are
    counted drops, none silently lost."""
    import random

    rnd = random.Random(3).random
    pre = [_cycle_items(k, rnd) for k in range(2000)]
    rec = Recorder(tmp_path / "backlog.mcap", max_age_s=1e9)  # (the helper thread out of the picture)
    pid = rec._svc.proc.pid
    worst = 0.0
    clock = time.thread_time
    gc.disable()  # as the real-time runner does (a collection of the test process's heap is not the recorder's)
    try:
        os.kill(pid, signal.SIGSTOP)
        try:
            stalled = 9000  # 9 s of a 1 kHz loop: more than the pipe (~2.7 s) and the backlog (5 s) hold
            for k in range(stalled):
                t0 = clock()
                rec.record_many(k * 1e-3, pre[k % 2000])
                worst = max(worst, clock() - t0)
            assert rec.dropped > 0  # the bound was hit: counted
            assert len(rec._q) <= rec._cap_many
        finally:
            os.kill(pid, signal.SIGCONT)
        k = stalled
        # the writer is back, the loop goes on at <= 2x real time: the writer (niceness 5) beside two busy
        # processes gets 14-25 % of a core, 4400-7900 cycles/s at 31.5 us each; at 5x (~4700 cycles/s here)
        # it could fall behind for good (a clean-clone CI run beside two busy loops: 4580 left after 60000)
        while k < stalled + 2000 or len(rec._q) > 100:
            assert k < stalled + 60_000, f"the backlog does not drain: {len(rec._q)} cycles"
            t0 = clock()
            rec.record_many(k * 1e-3, pre[k % 2000])
            worst = max(worst, clock() - t0)
            k += 1
            if not k % 2:
                time.sleep(0.001)
    finally:
        gc.enable()
    dropped = rec.dropped
    rec.close()
    # the thread's CPU time still grows with the machine's load on this VM (5.6 ms once in CI beside
    # two busy loops, under 3 ms in the runs before): 10 ms is 5x below the stall limit, and the
    # defect this guards against took 78 ms
    assert worst < 10e-3, f"worst record_many(): {worst * 1e3:.1f} ms of CPU"
    assert rec.written + rec.dropped == 6 * k and rec.dropped == dropped, (rec.written, rec.dropped, dropped)


def on_disk(path, topic, n, timeout=60.0):
    """Wait until the file (still being written) holds ``n`` messages of ``topic`` up to its
    last flush; the writer process runs at a niceness of its own, slow on a loaded machine."""
    deadline = time.monotonic() + timeout
    got = None
    while time.monotonic() < deadline:
        try:
            got = len(LogFile(path).by_topic.get(topic, ()))
        except Exception as err:  # nothing flushed yet
            got = err
        if got == n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path}: {got!r} {topic} messages on disk after {timeout} s, expected {n}")


def _stopped_writer():
    """This process's writer process, stopped (SIGSTOP: as a writer stuck in I/O, alive but not reading)."""
    svc = R.writer_service()
    os.kill(svc.proc.pid, signal.SIGSTOP)
    return svc


def test_close_with_a_stuck_writer_returns_in_time_and_says_what_was_lost(tmp_path, no_gc_pauses):
    """A writer alive but not reading (a hung disk or NFS mount: SIGSTOP here): close() gives
    up after stall_timeout_s without progress, kills it (the next recorder gets a new one) and
    raises, naming the writer process and what the incomplete log lost (it waited for ever)."""
    path = tmp_path / "hung.mcap"
    rec = Recorder(path, stall_timeout_s=1.0, max_age_s=0.05)
    for k in range(500):
        rec.record_many(k * 1e-3, (("/loop", _loop_values(k)), ("/task_state", (0.25, 0.25, 0.0, 0.0, 0.5))))
    on_disk(path, "/loop", 500)  # sent by the helper thread, written, flushed (every 0.5 s)
    svc = _stopped_writer()
    assert rec._svc is svc
    try:
        n = 20_000  # more than the pipe holds: some are still queued here at close()
        for k in range(500, n):
            rec.record_many(k * 1e-3, (("/loop", _loop_values(k)), ("/task_state", (0.25, 0.25, 0.0, 0.0, 0.5))))
        queued = sum(len(e[2]) if e[0] is None else 1 for e in rec._q)
        t0 = time.monotonic()
        with pytest.raises(RuntimeError) as err:
            rec.close()
        took = time.monotonic() - t0
    finally:
        if svc.proc.poll() is None:
            os.kill(svc.proc.pid, signal.SIGCONT)
    msg = str(err.value)
    assert took < rec._deadline_s + 1.0 and took < 5.0, (took, rec._deadline_s)
    assert f"writer process (pid {svc.proc.pid})" in msg and "took nothing from this log's pipe for 1 s" in msg
    assert f"{path} is incomplete" in msg and "records never sent" in msg and "KiB" in msg, msg
    assert rec.dropped >= queued > 0, (rec.dropped, queued)
    assert svc.proc.wait(10) == -signal.SIGKILL  # killed: not left stopped for ever
    assert not svc.alive() and "was killed" in svc.describe_exit()
    lg = LogFile(path)  # readable up to the last flush, and says it is incomplete
    assert lg.truncated is not None and len(lg.by_topic["/loop"]) == 500
    # the next recorder gets a new writer process and a complete log
    with Recorder(tmp_path / "next.mcap") as nxt:
        nxt.record("/loop", 0.0, _loop_values(0))
    assert nxt._svc is not svc and nxt.written == 1 and nxt.dropped == 0


def test_lockstep_back_pressure_gives_up_a_stuck_writer(tmp_path, no_gc_pauses):
    """Lockstep waits for a slow writer, but not for ever for one that takes nothing: after
    stall_timeout_s the run goes on without its log (records counted as dropped), close() raises."""
    rec = Recorder(tmp_path / "bp-hung.mcap", queue_size=2000, backpressure=True, stall_timeout_s=0.5)
    svc = _stopped_writer()
    try:
        t0 = time.monotonic()
        n = 40_000  # more than pipe and queue hold
        for k in range(n):
            rec.record("/loop", k * 1e-3, _loop_values(k))
        took = time.monotonic() - t0
        assert rec.dropped > 0 and 0.4 < took < 4.0, (rec.dropped, took)
        with pytest.raises(RuntimeError, match=r"writer process \(pid \d+\) took nothing .* while the run waited"):
            rec.close()
    finally:
        if svc.proc.poll() is None:
            os.kill(svc.proc.pid, signal.SIGCONT)
    assert svc.proc.wait(10) == -signal.SIGKILL


def test_a_stuck_writer_fails_the_recorder_when_it_opens(tmp_path, no_gc_pauses):
    """A first frame the pipe cannot take (large attachments) and a writer that does not read:
    the Recorder raises after stall_timeout_s (no run without its log, no hang)."""
    svc = _stopped_writer()
    try:
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"writer process \(pid \d+\) took nothing .* while opening the log"):
            Recorder(tmp_path / "open-hung.mcap", stall_timeout_s=0.5,
                     attachments=[("big.bin", os.urandom(3 << 20), "application/octet-stream")])
        assert time.monotonic() - t0 < 4.0
    finally:
        if svc.proc.poll() is None:
            os.kill(svc.proc.pid, signal.SIGCONT)
    assert svc.proc.wait(10) == -signal.SIGKILL
    assert R.writer_service() is not svc
    from rpmctl.errors import LogError

    with pytest.raises(LogError, match="an empty recording"):  # what is on disk says what happened
        LogFile(tmp_path / "open-hung.mcap")
