"""CPU seconds of a command over ALL its processes (worker pools, forkservers included).

``/usr/bin/time`` counts a descendant only once its parent has waited for it, so pool workers
reaped late (or by a forkserver that is itself killed) may be missed. This wrapper starts the
command in a new session and polls ``/proc`` every ``--interval`` seconds, keeping the last
``utime + stime`` seen for every process of that session; it also prints the kernel's count for
waited-for descendants (``RUSAGE_CHILDREN``). The larger of the two is the figure to quote (the
poll misses only processes that live shorter than one interval).

Usage: ``python benchmarks/cpu_all.py [--interval 0.05] -- taskmp study all --quick``
(Linux only). Prints one line: wall, polled CPU, rusage CPU, nproc, CPU model.
"""

import argparse
import os
import resource
import subprocess
import sys
import time

from taskmp_drake._threads import cpu_model


def _session_times(sid, tick):
    """{(pid, start time): cpu seconds} of the live processes of session ``sid``."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        # fields[0] is field 3 (state) of proc(5): session is field 6, utime 14, stime 15, start 22
        if int(fields[3]) != sid:
            continue
        out[(int(entry), int(fields[19]))] = (int(fields[11]) + int(fields[12])) / tick
    return out


def measure(cmd, interval=0.05):
    """Run ``cmd``; return (exit status, wall s, polled CPU s, rusage CPU s, processes seen)."""
    tick = os.sysconf("SC_CLK_TCK")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, start_new_session=True)
    seen = {}
    while proc.poll() is None:
        seen.update(_session_times(proc.pid, tick))
        time.sleep(interval)
    # stragglers of the session (e.g. a resource tracker) still alive after the root exited
    for _ in range(100):
        live = _session_times(proc.pid, tick)
        if not live:
            break
        seen.update(live)
        time.sleep(interval)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    ru = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return proc.returncode, wall, sum(seen.values()), ru, len(seen)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--interval", type=float, default=0.05, help="poll period in s (default 0.05)")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="the command (after --)")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        p.error("no command given")
    rc, wall, cpu, ru, n = measure(cmd, args.interval)
    print(f"wall {wall:.1f} s; CPU {max(cpu, ru):.1f} s over all processes (polled {cpu:.1f} s "
          f"over {n} processes, rusage of waited children {ru:.1f} s); nproc {os.cpu_count()}; "
          f"{cpu_model()}; load {os.getloadavg()[0]:.1f}; exit {rc}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
