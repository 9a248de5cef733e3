// k6 load test of the bidirectional cylindtrack.v1.TrackingService/Track
// stream (k6/net/grpc Stream API). See tools/k6/README.md.
//
// Every iteration of every VU is one session: a stream opened with its own
// session id (k6/<run>/<vu>/<iteration>), then FRAMES frames of the data file
// sent closed-loop (frame i+1 goes out when the answer to frame i is in, as
// `cylindtrack loadgen` does), each answer checked (one per frame, in order,
// for this session, no in-band `error`), then the half-close, and once the
// server has ended the stream, CloseSession on the same id (or END_GRACE_MS
// after the half-close where k6 lost the stream's `end` event, see `finish`).
//
// Environment (k6 run -e NAME=value, or the process environment):
//   TARGET      host:port of the gRPC door (127.0.0.1:50051)
//   VUS         concurrent streams (2)
//   DURATION    run for this long (e.g. 30s), VUS streams at any time; or
//   ITERATIONS  streams per VU (1 when DURATION is not set); not both
//   MAX_DURATION    with ITERATIONS: the run's limit (10m)
//   FRAMES      frames per stream (every frame of DATA); at most DATA's count
//   DATA        frames file from make_data.py (frames.json beside this script);
//               relative paths are taken from the current directory ($PWD)
//   WIDTH, HEIGHT, FPS, PRESET   the `open` message (DATA's, which its boxes were drawn for)
//   API_KEY     sent as `authorization: Bearer <key>` (or CYLINDTRACK_API_KEY)
//   TLS_CA      CA certificate (PEM file): TLS instead of plaintext; with
//   TLS_CERT, TLS_KEY   a client certificate for mutual TLS
//   PROTO_DIR   the proto import path (the repository's proto/)
//   GRACEFUL_STOP   with DURATION: how long streams in flight may finish (30s)
//   SESSION_PREFIX  first part of the session ids (k6)
//   SHARED_DATA=1   one copy of DATA for all VUs (slower; for large files)
//   DISCARD_RESPONSES=1   answers counted, not decoded nor checked (faster)
//   END_GRACE_MS    how long a finished stream waits for k6's `end` event
//               before it is wrapped up without it (5000)

import grpc from 'k6/net/grpc';
import { check } from 'k6';
import exec from 'k6/execution';
import { SharedArray } from 'k6/data';
import { Counter, Trend } from 'k6/metrics';
import { setTimeout, clearTimeout } from 'k6/timers';

const env = __ENV;

function int(name, fallback) {
  const raw = env[name];
  if (raw === undefined || raw === '') return fallback;
  const v = Number(raw);
  if (!Number.isInteger(v) || v < 1) throw new Error(`${name}=${raw}: a positive integer is needed`);
  return v;
}

// k6's open() resolves a relative path against the script's folder; for the
// environment's paths the caller's current directory is what one means.
function fromCwd(path) {
  if (path.startsWith('/') || !env.PWD) return path;
  return `${env.PWD}/${path}`;
}

const TARGET = env.TARGET || '127.0.0.1:50051';
const VUS = int('VUS', 2);
const DURATION = env.DURATION || '';
if (DURATION && env.ITERATIONS) throw new Error('set DURATION or ITERATIONS, not both');
const ITERATIONS = int('ITERATIONS', 1);
const DATA = env.DATA ? fromCwd(env.DATA) : './frames.json';
const PROTO_DIR = env.PROTO_DIR ? fromCwd(env.PROTO_DIR) : '../../proto';
const API_KEY = env.API_KEY || env.CYLINDTRACK_API_KEY || '';
const PREFIX = env.SESSION_PREFIX || 'k6';
const END_GRACE_MS = int('END_GRACE_MS', 5000);

// Each VU parses the file once. SHARED_DATA=1 keeps one copy for all VUs
// (k6's SharedArray) at the price of a copy of the frame on every access:
// 15-30 % fewer frames/s here, for files too large to hold once per VU.
const FRAMES_DATA = env.SHARED_DATA === '1'
  ? new SharedArray('frames', () => JSON.parse(open(DATA)).frames)
  : JSON.parse(open(DATA)).frames;
const META = new SharedArray('meta', () => {
  const doc = JSON.parse(open(DATA));
  if (!Array.isArray(doc.frames) || doc.frames.length === 0) {
    throw new Error(`${DATA}: no "frames" (write it with tools/k6/make_data.py)`);
  }
  return [{ width: doc.width, height: doc.height, fps: doc.fps, preset: doc.preset, count: doc.frames.length }];
})[0];
const FRAMES = int('FRAMES', META.count);
if (FRAMES > META.count) {
  throw new Error(`FRAMES=${FRAMES}, but ${DATA} has ${META.count}: python3 tools/k6/make_data.py --frames ${FRAMES}`);
}
const OPEN = {
  width: int('WIDTH', META.width),
  height: int('HEIGHT', META.height),
  fps: Number(env.FPS || META.fps || 30),
  preset: env.PRESET || META.preset || 'cylindtrack',
  input: 'INPUT_KIND_DETECTIONS',
};

const client = new grpc.Client();
client.load([PROTO_DIR], 'cylindtrack/v1/tracking.proto');

const TLS = env.TLS_CA
  ? Object.assign(
      { cacerts: [open(fromCwd(env.TLS_CA))] },
      env.TLS_CERT ? { cert: open(fromCwd(env.TLS_CERT)), key: open(fromCwd(env.TLS_KEY)) } : {},
    )
  : null;
const CALL_PARAMS = { metadata: API_KEY ? { authorization: `Bearer ${API_KEY}` } : {} };
// DISCARD_RESPONSES=1: k6 does not decode the answers (its
// discardResponseMessage), which is most of its cost per frame, so it sends
// about 2.5 times the frames/s; the answers are then only counted: their order,
// session and in-band errors go unchecked, as with ghz (read the server's
// cylindtrack_frame_errors_total instead).
const DISCARD = env.DISCARD_RESPONSES === '1';
const STREAM_PARAMS = Object.assign({ discardResponseMessage: DISCARD }, CALL_PARAMS);

// Per frame: send to its answer, ms (k6 has no clock finer than Date.now():
// the samples are whole milliseconds, so percentiles below a few ms are
// coarse; the mean is not biased by it).
const frameRtt = new Trend('track_frame_rtt', true);
const framesSent = new Counter('track_frames_sent');
const framesAnswered = new Counter('track_frames_answered');
// Answers carrying an in-band `error` (tagged with its code).
const frameErrors = new Counter('track_frame_errors');
// Frames a stream was to send that got no answer (a stream ended early).
const framesUnanswered = new Counter('track_frames_unanswered');
// Streams that ended with a gRPC status other than OK (tagged with the code).
const streamErrors = new Counter('track_stream_errors');
// Streams wrapped up without k6's `end` event (see `finish` below). Not a
// threshold: it counts a race in k6, not a fault of the server.
const streamEndsLost = new Counter('track_stream_ends_lost');

export const options = {
  scenarios: {
    track: DURATION
      ? { executor: 'constant-vus', vus: VUS, duration: DURATION, gracefulStop: env.GRACEFUL_STOP || '30s' }
      : { executor: 'per-vu-iterations', vus: VUS, iterations: ITERATIONS, maxDuration: env.MAX_DURATION || '10m' },
  },
  thresholds: {
    track_frames_answered: ['count>0'],
    track_frame_errors: ['count==0'],
    track_frames_unanswered: ['count==0'],
    track_stream_errors: ['count==0'],
    checks: ['rate==1'],
  },
  summaryTrendStats: ['avg', 'min', 'med', 'p(90)', 'p(99)', 'max', 'count'],
};

// One id for the run, so that a second run within the server's idle timeout
// does not attach to the sessions of the first.
export function setup() {
  return { run: `${Date.now().toString(36)}${Math.floor(Math.random() * 36 ** 4).toString(36)}` };
}

let connected = false;

export default function (data) {
  // Zero samples, so that every counter is in the summary even when clean.
  frameErrors.add(0);
  framesUnanswered.add(0);
  streamErrors.add(0);
  streamEndsLost.add(0);
  if (!connected) {
    try {
      client.connect(TARGET, TLS ? { plaintext: false, tls: TLS } : { plaintext: true });
    } catch (e) {
      // No server: this stream's frames count as unanswered (and the run fails).
      streamErrors.add(1, { code: 'CONNECT' });
      framesUnanswered.add(FRAMES);
      console.error(`connect ${TARGET}: ${e}`);
      return;
    }
    connected = true;
  }
  const sessionId = `${PREFIX}/${data.run}/${exec.vu.idInTest}/${exec.vu.iterationInScenario}`;
  const stream = new grpc.Stream(client, 'cylindtrack.v1.TrackingService/Track', STREAM_PARAMS);
  let next = 0; // the frame whose answer is due
  let sentAt = 0;
  let sentIndex = '';
  let answered = 0;

  function send() {
    const frame = FRAMES_DATA[next];
    sentIndex = String(frame.frameIndex);
    sentAt = Date.now();
    stream.write({ frame });
    framesSent.add(1);
  }

  stream.on('data', (r) => {
    frameRtt.add(Date.now() - sentAt);
    answered += 1;
    framesAnswered.add(1);
    if (!DISCARD) {
      check(r, {
        // uint64 fields arrive as strings (proto3 JSON).
        'one answer per frame, in order': (m) => m.frameIndex === sentIndex && m.sessionId === sessionId,
        'no in-band error': (m) => !m.error,
      });
      if (r.error) {
        frameErrors.add(1, { code: r.error.code });
        console.warn(`${sessionId} frame ${sentIndex}: ${r.error.code} ${r.error.message}`);
      }
    }
    next += 1;
    if (next < FRAMES) {
      send();
    } else {
      stream.end();
      awaitEnd();
    }
  });

  // The stream's wrap-up: what it left unanswered, then CloseSession, once.
  // It runs on k6's `end` event, and otherwise from a timer armed when the
  // stream is half-closed or fails: k6 (v1.1.0, and its main branch as of
  // 2026-12) can drop `end`, because its stream marks itself done before it
  // queues the event, and the stream's own loop, woken by that, closes the
  // task queue that then discards the event (how often: tools/k6/README.md).
  let finished = false;
  let endTimer = null;
  function finish(lost) {
    if (finished) return;
    finished = true;
    if (endTimer !== null) clearTimeout(endTimer);
    if (lost) streamEndsLost.add(1);
    framesUnanswered.add(FRAMES - answered);
    const res = client.invoke(
      'cylindtrack.v1.TrackingService/CloseSession',
      { sessionId },
      CALL_PARAMS,
    );
    check(res, { 'session closed': (x) => x.status === grpc.StatusOK && x.message && x.message.closed === true });
  }
  function awaitEnd() {
    if (endTimer === null && !finished) endTimer = setTimeout(() => finish(true), END_GRACE_MS);
  }

  stream.on('error', (e) => {
    streamErrors.add(1, { code: String(e.code) });
    console.error(`${sessionId}: stream ended with code ${e.code}: ${e.message}`);
    awaitEnd();
  });

  stream.on('end', () => finish(false));

  stream.write({ open: Object.assign({ sessionId }, OPEN) });
  send();
}
