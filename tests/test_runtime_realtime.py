"""Real-time scheduling: config validation and TOML loading, the applied path (in a child process,
so this test process keeps its scheduling) and the fallback path (OS calls refused)."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from onboard.runtime import realtime
from onboard.runtime.config import ConfigError, dump_config, load_config
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus, apply_realtime, current_policy

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class DaemonCfg:
    name: str = "d"
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)


def test_defaults_and_validation() -> None:
    cfg = RealtimeConfig()
    assert (cfg.policy, cfg.priority, cfg.lock_memory) == ("fifo", 50, True)
    for bad in ({"priority": 0}, {"priority": 100}, {"priority": True}, {"policy": "rr"}, {"fallback_nice": 3}):
        with pytest.raises(ValueError):
            RealtimeConfig(**bad)  # type: ignore[arg-type]


def test_toml_section(tmp_path: Path) -> None:
    p = tmp_path / "d.toml"
    p.write_text('name = "x"\n[realtime]\npolicy = "other"\npriority = 70\nlock_memory = false\n')
    cfg = load_config(p, DaemonCfg)
    assert cfg.realtime == RealtimeConfig(policy="other", priority=70, lock_memory=False)
    p.write_text('name = "x"\n')
    assert load_config(p, DaemonCfg).realtime == RealtimeConfig()
    p.write_text(dump_config(cfg))
    assert load_config(p, DaemonCfg) == cfg
    p.write_text('[realtime]\npriority = 120\npolcy = "fifo"\n')
    with pytest.raises(ConfigError) as ei:
        load_config(p, DaemonCfg)
    text = str(ei.value)
    assert "realtime.priority" in text and "out of range" in text and "did you mean 'realtime.policy'" in text


_CHILD = """
import json, os, sys
from onboard.runtime.realtime import RealtimeConfig, apply_realtime
cfg = RealtimeConfig(**json.loads(sys.argv[1]))
st = apply_realtime(cfg)
print(json.dumps({"status": st.as_dict(), "sched": os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK,
                  "prio": os.sched_getparam(0).sched_priority,
                  "locked_kb": [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck")][0]}))
"""


def _child(cfg: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(cfg)], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _fifo_permitted() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling")
def test_applied_in_child_process() -> None:
    res = _child({"policy": "fifo", "priority": 42, "lock_memory": True})
    st = res["status"]
    if not _fifo_permitted():
        assert st["policy"] == "other" and "SCHED_FIFO refused" in st["fallback_reason"]
        return
    assert st["policy"] == "fifo" and st["priority"] == 42
    assert res["sched"] == os.SCHED_FIFO and res["prio"] == 42
    if st["memory_locked"]:
        assert res["locked_kb"] > 0
    else:
        assert "mlockall refused" in st["fallback_reason"]
    if st["memory_locked"]:
        assert st["fallback_reason"] is None


_CHILD_THREADS = """
import json, os, threading
from onboard.runtime.realtime import RealtimeConfig, apply_realtime
started, release, tids = threading.Event(), threading.Event(), []
def worker():
    tids.append(threading.get_native_id())
    started.set()
    release.wait(10)
t = threading.Thread(target=worker); t.start(); started.wait(10)
st = apply_realtime(RealtimeConfig(priority=41, lock_memory=False))
print(json.dumps({"policy": st.policy, "earlier_thread": [os.sched_getscheduler(tids[0]) & ~os.SCHED_RESET_ON_FORK,
                  os.sched_getparam(tids[0]).sched_priority]}))
release.set(); t.join()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling")
def test_threads_started_before_get_the_policy_too() -> None:
    # A thread left on SCHED_OTHER holding the GIL while the load preempts it stalls the loop.
    if not _fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted here")
    out = subprocess.run([sys.executable, "-c", _CHILD_THREADS], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res == {"policy": "fifo", "earlier_thread": [os.SCHED_FIFO, 41]}


def test_other_changes_nothing() -> None:
    res = _child({"policy": "other", "lock_memory": False})
    assert res["status"] == {"policy": "other", "priority": 0, "memory_locked": False, "fallback_reason": None,
                             "nice": os.getpriority(os.PRIO_PROCESS, 0)}
    assert res["sched"] == os.SCHED_OTHER and res["locked_kb"] == 0


def test_fallback_when_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple] = []

    def refuse(*args: object) -> None:
        calls.append(("sched", *args))
        raise PermissionError(errno.EPERM, "Operation not permitted")

    def refuse_lock(flags: int) -> None:
        calls.append(("mlockall", flags))
        raise OSError(errno.ENOMEM, "Cannot allocate memory")

    def nice(which: int, who: int, value: int) -> None:
        calls.append(("nice", value))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_mlockall", refuse_lock)
    monkeypatch.setattr(os, "setpriority", nice)
    before = current_policy()
    st = apply_realtime(RealtimeConfig(priority=60, fallback_nice=-5))
    assert isinstance(st, RealtimeStatus)
    assert (st.policy, st.priority, st.memory_locked, st.realtime) == ("other", 0, False, False)
    assert current_policy() == before == ("other", 0)
    assert st.fallback_reason is not None
    assert "SCHED_FIFO refused: EPERM" in st.fallback_reason and "RLIMIT_RTPRIO" in st.fallback_reason
    assert "mlockall refused: ENOMEM" in st.fallback_reason and "LimitMEMLOCK" in st.fallback_reason
    assert ("nice", -5) in calls and ("mlockall", realtime.MCL_CURRENT | realtime.MCL_FUTURE) in calls
    assert "fallback" in st.summary()


def test_fallback_nice_refused_too(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "setpriority", refuse)
    st = apply_realtime(RealtimeConfig(lock_memory=False))
    assert st.policy == "other" and not st.memory_locked
    assert st.fallback_reason is not None and "nice -10 refused: EPERM" in st.fallback_reason
    assert "mlockall" not in st.fallback_reason


def test_loop_bench_reports_the_scheduling(capsys: pytest.CaptureFixture[str]) -> None:
    from onboard.runtime.bench_loop import main, run_bench

    r = run_bench(200.0, 0.05, realtime=RealtimeConfig(policy="other", lock_memory=False))
    assert r["ticks"] == 10 and r["realtime"]["policy"] == "other" and r["realtime"]["fallback_reason"] is None
    assert "realtime" not in run_bench(200.0, 0.02)
    main(["--rate", "200", "--seconds", "0.05", "--realtime", "other", "--no-mlock", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["ticks"] == 10 and out["realtime"]["memory_locked"] is False
