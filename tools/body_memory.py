#!/usr/bin/env python3
"""Resident memory of `cylindtrack serve` while N clients send large bodies
at once over HTTP (60 MiB image posts, each dribbled at the network's pace):
the server's RSS before and at its peak, and how each request was answered.

  tools/body_memory.py [--clients 16] [--mib 60]
"""
import argparse, re, socket, subprocess, threading, time, os

p = argparse.ArgumentParser()
p.add_argument("--clients", type=int, default=16)
p.add_argument("--mib", type=int, default=60)
p.add_argument("--bin", default="./target/release/cylindtrack")
a = p.parse_args()
env = dict(os.environ, CYLINDTRACK__STORE__URL="none", CYLINDTRACK__DETECTOR__MODEL="", CYLINDTRACK__LOG__LEVEL="warn")
server = subprocess.Popen([a.bin, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
http = re.search(r"http=(\S+)", server.stdout.readline()).group(1)
host, port = http.split(":")

def rss():
    for l in open(f"/proc/{server.pid}/status"):
        if l.startswith("VmRSS:"):
            return int(l.split()[1]) / 1024
    return 0.0

def create():
    s = socket.create_connection((host, int(port)))
    body = b'{"session_id":"big","width":4096,"height":2048}'
    s.sendall(b"POST /v1/sessions HTTP/1.1\r\nhost: x\r\nconnection: close\r\ncontent-type: application/json\r\n"
              + f"content-length: {len(body)}\r\n\r\n".encode() + body)
    s.recv(65536)
    s.close()

create()
time.sleep(0.5)
before = rss()
peak = [before]
answers = []
size = a.mib << 20
chunk = b"\0" * (1 << 20)

def client():
    s = socket.create_connection((host, int(port)))
    s.sendall(b"POST /v1/sessions/big/images?frame_index=1 HTTP/1.1\r\nhost: x\r\nconnection: close\r\n"
              + f"content-type: image/png\r\ncontent-length: {size}\r\n\r\n".encode())
    try:
        for _ in range(a.mib):
            s.sendall(chunk)
    except OSError:
        pass  # refused before the body was read: the server closed
    s.settimeout(30)
    try:
        answers.append(s.recv(200).split(b"\r\n")[0].decode())
    except OSError as e:
        answers.append(f"no answer ({e})")
    s.close()

stop = False
def sample():
    while not stop:
        peak[0] = max(peak[0], rss())
        time.sleep(0.01)
sampler = threading.Thread(target=sample)
sampler.start()
threads = [threading.Thread(target=client) for _ in range(a.clients)]
for t in threads:
    t.start()
for t in threads:
    t.join()
stop = True
sampler.join()
server.terminate()
server.wait()
counts = {}
for x in answers:
    counts[x] = counts.get(x, 0) + 1
print(f"{a.clients} clients x {a.mib} MiB: RSS {before:.0f} MiB before, {peak[0]:.0f} MiB peak; answers {counts}")
