"""Run a command; write its wall time and its CPU split into its own and its children's.

    python3 scripts/cpu_split.py OUT -- COMMAND [ARGS...]

OUT gets one line: `wall_s own_s children_s` (user + system seconds). The command's own
CPU (every thread of it) is read from /proc/<pid>/stat every 10 ms while it runs; the
total, children included, from its rusage when it ends (wait4 counts the descendants it
waited for). Children = total - own.

Why not `/usr/bin/time` around each child: it prints user and system time in whole
centiseconds, truncated, and a stage process of a batch uses 10-30 ms, so summing 170
such lines lost ~1.5 s of a 10k-episode run's stage CPU and showed it as the
orchestrator's (benchmarks before 2026-12-25 evening).
"""

import os
import subprocess
import sys
import time


def main():
    out = sys.argv[1]
    assert sys.argv[2] == "--", "usage: cpu_split.py OUT -- COMMAND..."
    cmd = sys.argv[3:]
    tck = os.sysconf("SC_CLK_TCK")
    t0 = time.monotonic()
    p = subprocess.Popen(cmd)
    own = 0.0
    stat = f"/proc/{p.pid}/stat"
    while True:
        try:
            with open(stat) as f:
                fields = f.read().rsplit(")", 1)[1].split()
            # utime and stime (fields 14 and 15; 11 and 12 after the name).
            own = (int(fields[11]) + int(fields[12])) / tck
            if fields[0] == "Z":
                break
        except (OSError, IndexError, ValueError):
            break
        time.sleep(0.01)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.monotonic() - t0
    total = ru.ru_utime + ru.ru_stime
    with open(out, "w") as f:
        f.write(f"{wall:.3f} {own:.3f} {max(total - own, 0.0):.3f}\n")
    code = os.waitstatus_to_exitcode(status)
    sys.exit(code if code >= 0 else 1)


if __name__ == "__main__":
    main()
