#!/usr/bin/env python3
"""Two builds of `cylindtrack` against each other in one run: the tracker
step (`bench speed`, N = 20, 100, 500), the service against its echo
(`bench service`) and offline `track` as a whole process on the benchmark
scene, rounds interleaved (A, B, B, A, ...) so that the machine's drift
falls on both. Reports each figure's median per build and the ratio B / A.
First it checks that both give byte-identical `simulate`, `track` and
`eval` outputs on the simulated suite (every scenario), and stops if not.

  tools/bench_profile.py --a target/fat/cylindtrack --b target/release/cylindtrack --rounds 4
"""
import argparse, filecmp, json, os, statistics, subprocess, tempfile, time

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


SCENARIOS = ["seam", "crowd", "turning", "mixed"]
work = tempfile.mkdtemp(prefix="bench_profile_")


def outputs(binary, tag):
    """simulate -> track -> eval on every scenario; the files it wrote."""
    files = []
    for scenario in SCENARIOS:
        root = os.path.join(work, tag, scenario)
        subprocess.run([binary, "simulate", "--scenario", scenario, "--seed", "1", "--out", root], check=True,
                       capture_output=True)
        seq = os.path.join(root, os.listdir(root)[0])
        tracks = os.path.join(root, "tracks.txt")
        # simulate's default frame, 2048x480
        subprocess.run([binary, "track", "--detections", os.path.join(seq, "det", "det.txt"), "--ego",
                        os.path.join(seq, "ego.txt"), "--width", "2048", "--height", "480", "--out", tracks],
                       check=True, capture_output=True)
        table = subprocess.run([binary, "eval", "--gt", os.path.join(seq, "gt", "gt.txt"), "--tracks", tracks,
                                "--width", "2048", "--height", "480"], check=True, capture_output=True).stdout
        with open(os.path.join(root, "eval.txt"), "wb") as f:
            f.write(table)
        for dirpath, _, names in os.walk(root):
            files += [os.path.relpath(os.path.join(dirpath, n), os.path.join(work, tag)) for n in names]
    return sorted(files)


files_a, files_b = outputs(a.a, "a"), outputs(a.b, "b")
assert files_a == files_b, (files_a, files_b)
differ = [f for f in files_a if not filecmp.cmp(os.path.join(work, "a", f), os.path.join(work, "b", f), shallow=False)]
if differ:
    raise SystemExit(f"outputs differ between the builds: {differ}")
print(f"simulate, track and eval: {len(files_a)} files byte-identical over {len(SCENARIOS)} scenarios", flush=True)

scenes = {}
for n in a.objects.split(","):
    scenes[n] = os.path.join(work, f"scene_{n}.txt")
    subprocess.run([a.a, "bench", "scene", "--objects", n, "--frames", "1000", "--out", scenes[n]], check=True)


def offline_track(binary, n):
    """Seconds for `track` over the scene as a whole process, best of 3."""
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        subprocess.run([binary, "track", "--detections", scenes[n], "--width", "3840", "--height", "1920",
                        "--out", os.path.join(work, f"track_{n}.txt")], check=True, capture_output=True)
        best = min(best, time.perf_counter() - start)
    return best


figures = {a.a_name: {}, a.b_name: {}}


def note(build, key, value):
    figures[build].setdefault(key, []).append(value)


for r in range(a.rounds):
    order = [(a.a_name, a.a), (a.b_name, a.b)] if r % 2 == 0 else [(a.b_name, a.b), (a.a_name, a.a)]
    for name, binary in order:
        for n in a.objects.split(","):
            note(name, f"tracker step, N = {n} (us)", speed(binary, int(n)))
            note(name, f"offline track, 1000 frames, N = {n} (s)", offline_track(binary, n))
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
