#!/usr/bin/env python3
"""Two builds of `cylindtrack` against each other in one run: the tracker
step (`bench speed`, N = 20, 100, 500) and the service against its echo
(`bench service`), rounds interleaved (A, B, B, A, ...) so that the
machine's drift falls on both. Reports each figure's median per build and
the ratio B / A.

  tools/bench_profile.py --a target/fat/cylindtrack --b target/release/cylindtrack --rounds 4
"""
import argparse, json, statistics, subprocess

p = argparse.ArgumentParser()
p.add_argument("--a", required=True, help="the baseline binary")
p.add_argument("--b", required=True, help="the candidate binary")
p.add_argument("--a-name", default="A")
p.add_argument("--b-name", default="B")
p.add_argument("--rounds", type=int, default=4)
p.add_argument("--objects", default="20,100,500")
p.add_argument("--sessions", default="1,16")
p.add_argument("--frames", type=int, default=3000, help="frames per session of bench service")
p.add_argument("--markdown", default=None)
a = p.parse_args()


def speed(binary, n):
    out = subprocess.run([binary, "bench", "speed", "--objects", str(n), "--repeats", "3"],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out)["us_per_frame"]


def service(binary):
    out = subprocess.run([binary, "bench", "service", "--sessions", a.sessions, "--frames", str(a.frames),
                          "--rounds", "3", "--json"], check=True, capture_output=True, text=True).stdout
    return json.loads(out)


figures = {a.a_name: {}, a.b_name: {}}


def note(build, key, value):
    figures[build].setdefault(key, []).append(value)


for r in range(a.rounds):
    order = [(a.a_name, a.a), (a.b_name, a.b)] if r % 2 == 0 else [(a.b_name, a.b), (a.a_name, a.a)]
    for name, binary in order:
        for n in a.objects.split(","):
            note(name, f"tracker step, N = {n} (us)", speed(binary, int(n)))
        report = service(binary)
        for row in report:
            note(name, f"service frames/s, {row['sessions']} sessions", row["service"]["frames_per_second"])
            note(name, f"service / echo, {row['sessions']} sessions", row["throughput_ratio"])
    print(json.dumps({k: {f: v[-1] for f, v in figures[k].items()} for k in figures}), flush=True)

rows = []
for key in figures[a.a_name]:
    ma, mb = statistics.median(figures[a.a_name][key]), statistics.median(figures[a.b_name][key])
    rows.append((key, ma, mb, mb / ma))
lines = [f"| figure | {a.a_name} | {a.b_name} | {a.b_name} / {a.a_name} |", "|---|---|---|---|"]
lines += [f"| {k} | {ma:.3g} | {mb:.3g} | {r:.3f} |" for k, ma, mb, r in rows]
table = "\n".join(lines)
print(table)
if a.markdown:
    open(a.markdown, "w").write(f"Medians of {a.rounds} interleaved rounds.\n\n{table}\n")
