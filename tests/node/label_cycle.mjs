#!/usr/bin/env node
// A third-party client of prefdist's public gRPC API, in Node: it is given only the files in
// proto/ (and the standard gRPC server-reflection proto that @grpc/reflection ships), and
// does one whole labeling cycle against a running prefdist experiment:
//
//   1. discovery by server reflection v1 (grpc.reflection.v1.ServerReflection): the run must
//      list prefdist.v1.LabelingService and prefdist.v1.TrainerService;
//   2. GetIdentity (the sign-in check) and, where proto/ defines it, GetServerInfo;
//   3. LeaseQuery with a `wait` (long poll), asking again after `retry_after` until a query
//      comes or --timeout passes;
//   4. GetClip for both clips: the streamed chunks are concatenated and checked against the
//      Clip metadata (size_bytes, sha256; the clip id is the sha256 too) and the WebM magic;
//   5. SubmitLabel with a random request_id (retried with the same id on DEADLINE_EXCEEDED /
//      UNAVAILABLE), then once more with the same id, which must answer duplicate = true;
//   6. GetRunStatus: the initial-label target and the progress toward it.
//
// It prints one JSON line (ok, and what each step saw) and exits 0 only if every step passed.
//
//   node tests/node/label_cycle.mjs --target 127.0.0.1:50051 --token TOKEN
//   PREFDIST_TARGET=127.0.0.1:50051 PREFDIST_TOKEN=TOKEN node tests/node/label_cycle.mjs
//
// Options: --wait S (LeaseQuery's wait, default 5), --timeout S (give up leasing after this,
// default 60), --choice left|right|tie|incomparable (default left or right at random),
// --tls-ca PEM (connect with TLS), --proto-dir DIR (default the repository's proto/),
// --allow-v1alpha (if reflection v1 answers UNIMPLEMENTED, discover with v1alpha instead and
// say so in the output, rather than fail).
//
// Written against the API's current names (lease_expire_time, create_time, initial_labels,
// labels_answered, next_label_target, GetServerInfo); where the loaded proto/ still has an
// older name the output's `missing_fields` lists what was absent.

import { createHash, randomUUID } from "node:crypto";
import { readdirSync, readFileSync } from "node:fs";
import { createRequire } from "node:module";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { parseArgs } from "node:util";

import grpc from "@grpc/grpc-js";
import protoLoader from "@grpc/proto-loader";

const require = createRequire(import.meta.url);
const HERE = path.dirname(fileURLToPath(import.meta.url));
const ROOT = path.resolve(HERE, "..", "..");
const DOCUMENTED_CHUNK_BYTES = 64 * 1024; // labeling.proto: "chunks of at most 64 KiB"
const WEBM_MAGIC = Buffer.from([0x1a, 0x45, 0xdf, 0xa3]); // EBML header

const LOADER_OPTIONS = {
  keepCase: true, // the proto's own field names (lease_expire_time, not leaseExpireTime)
  longs: String,
  enums: String,
  defaults: true,
  oneofs: true,
};

class StepError extends Error {
  constructor(step, message, code) {
    super(message);
    this.step = step;
    this.code = code;
  }
}

function options() {
  const { values } = parseArgs({
    options: {
      target: { type: "string" },
      token: { type: "string" },
      wait: { type: "string", default: "5" },
      timeout: { type: "string", default: "60" },
      choice: { type: "string" },
      "tls-ca": { type: "string" },
      "proto-dir": { type: "string", default: path.join(ROOT, "proto") },
      "allow-v1alpha": { type: "boolean", default: false },
    },
    strict: true,
  });
  const target = values.target ?? process.env.PREFDIST_TARGET;
  const token = values.token ?? process.env.PREFDIST_TOKEN;
  if (!target || !token) {
    throw new StepError("arguments", "need --target HOST:PORT and --token TOKEN "
      + "(or $PREFDIST_TARGET and $PREFDIST_TOKEN)");
  }
  const choices = ["left", "right", "tie", "incomparable"];
  const choice = values.choice ?? (Math.random() < 0.5 ? "left" : "right");
  if (!choices.includes(choice)) {
    throw new StepError("arguments", `--choice must be one of ${choices.join(", ")}`);
  }
  return {
    target, token, choice,
    waitS: Number(values.wait),
    timeoutS: Number(values.timeout),
    tlsCa: values["tls-ca"],
    protoDir: values["proto-dir"],
    allowV1alpha: values["allow-v1alpha"],
  };
}

// -- loading the protos ---------------------------------------------------------------------

function loadPrefdist(protoDir) {
  const dir = path.join(protoDir, "prefdist", "v1");
  const files = readdirSync(dir).filter((f) => f.endsWith(".proto")).sort()
    .map((f) => path.join("prefdist", "v1", f));
  // google/protobuf/{duration,timestamp}.proto are among the well-known types protobufjs
  // (under proto-loader) bundles; they resolve without an include directory of their own.
  const definition = protoLoader.loadSync(files, { ...LOADER_OPTIONS, includeDirs: [protoDir] });
  return { definition, package: grpc.loadPackageDefinition(definition).prefdist.v1, files };
}

function loadReflection(version) {
  // @grpc/reflection ships the standard reflection protos (v1 and v1alpha), unchanged from
  // grpc/grpc-proto; only the file is used here, not its server implementation.
  const pkgDir = path.dirname(require.resolve("@grpc/reflection/package.json"));
  const protoDir = path.join(pkgDir, "build", "proto");
  const file = path.join("grpc", "reflection", version, "reflection.proto");
  const definition = protoLoader.loadSync(file, { ...LOADER_OPTIONS, includeDirs: [protoDir] });
  return grpc.loadPackageDefinition(definition).grpc.reflection[version].ServerReflection;
}

// Field names of a message type in a proto-loader package definition.
function fieldsOf(definition, typeName) {
  const type = definition[typeName];
  return new Set(type ? type.type.field.map((f) => f.name) : []);
}

// -- calls ------------------------------------------------------------------------------------

function deadline(seconds) {
  return new Date(Date.now() + seconds * 1000);
}

function unary(client, method, request, metadata, seconds = 10) {
  return new Promise((resolve, reject) => {
    client[method](request, metadata, { deadline: deadline(seconds) }, (err, reply) => {
      if (err) reject(err);
      else resolve(reply);
    });
  });
}

function codeName(code) {
  return Object.keys(grpc.status).find((k) => grpc.status[k] === code) ?? String(code);
}

function grpcFailure(step, err) {
  return new StepError(step, `${codeName(err.code)}: ${err.details ?? err.message}`,
    codeName(err.code));
}

function timestampISO(ts) {
  if (!ts) return null;
  const ms = Number(ts.seconds) * 1000 + Math.floor((ts.nanos ?? 0) / 1e6);
  return new Date(ms).toISOString();
}

function durationSeconds(d) {
  return d ? Number(d.seconds) + (d.nanos ?? 0) / 1e9 : null;
}

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

// -- the steps --------------------------------------------------------------------------------

// list_services over one reflection stream; resolves with the names, or rejects with the
// call's error (UNIMPLEMENTED where the server does not offer this reflection version).
function listServices(ServerReflection, target, creds, seconds = 10) {
  const client = new ServerReflection(target, creds);
  return new Promise((resolve, reject) => {
    const call = client.ServerReflectionInfo({ deadline: deadline(seconds) });
    let names = null;
    let fileBytes = 0;
    let labelingFile = false;
    call.on("data", (reply) => {
      if (reply.error_response) {
        reject(new Error(`reflection error ${reply.error_response.error_code}: `
          + reply.error_response.error_message));
        call.cancel();
      } else if (reply.list_services_response) {
        names = reply.list_services_response.service.map((s) => s.name);
      } else if (reply.file_descriptor_response) {
        for (const fd of reply.file_descriptor_response.file_descriptor_proto) {
          fileBytes += fd.length;
          labelingFile ||= fd.includes(Buffer.from("prefdist/v1/labeling.proto"));
        }
      }
    });
    call.on("error", (err) => {
      client.close();
      reject(err);
    });
    call.on("end", () => {
      client.close();
      resolve({ services: names ?? [], labeling_descriptor_bytes: fileBytes, labelingFile });
    });
    call.write({ host: "", list_services: "" });
    call.write({ host: "", file_containing_symbol: "prefdist.v1.LabelingService" });
    call.end();
  });
}

async function discover(target, creds, allowV1alpha) {
  const result = { version: "v1" };
  let found;
  try {
    found = await listServices(loadReflection("v1"), target, creds);
  } catch (err) {
    const code = codeName(err.code);
    result.v1_error = `${code}: ${err.details ?? err.message}`;
    if (code !== "UNIMPLEMENTED" || !allowV1alpha) {
      throw new StepError("reflection", code === "UNIMPLEMENTED"
        ? "the server does not offer server reflection v1 (grpc.reflection.v1."
          + "ServerReflection answered UNIMPLEMENTED); --allow-v1alpha falls back to v1alpha"
        : `reflection v1 failed: ${result.v1_error}`, code);
    }
    result.version = "v1alpha";
    try {
      found = await listServices(loadReflection("v1alpha"), target, creds);
    } catch (err2) {
      throw grpcFailure("reflection", err2);
    }
  }
  result.services = found.services;
  result.labeling_descriptor_bytes = found.labeling_descriptor_bytes;
  for (const name of ["prefdist.v1.LabelingService", "prefdist.v1.TrainerService"]) {
    if (!found.services.includes(name)) {
      throw new StepError("reflection", `${name} is not listed by reflection `
        + `${result.version} (listed: ${found.services.join(", ")})`);
    }
  }
  if (!found.labelingFile) {
    throw new StepError("reflection", "file_containing_symbol prefdist.v1.LabelingService "
      + "did not return prefdist/v1/labeling.proto");
  }
  return result;
}

async function lease(labeling, md, waitS, timeoutS) {
  const giveUp = Date.now() + timeoutS * 1000;
  let tries = 0;
  for (;;) {
    tries += 1;
    const left = Math.max(0, (giveUp - Date.now()) / 1000);
    const wait = Math.min(waitS, left);
    const request = { wait: { seconds: Math.floor(wait), nanos: Math.round((wait % 1) * 1e9) } };
    let reply;
    try {
      reply = await unary(labeling, "LeaseQuery", request, md, wait + 10);
    } catch (err) {
      throw grpcFailure("lease", err);
    }
    if (reply.query) return { reply, tries };
    if (Date.now() >= giveUp) {
      throw new StepError("lease", `no query to lease within ${timeoutS} s (${tries} tries)`);
    }
    const retryAfter = durationSeconds(reply.retry_after) ?? 1;
    await sleep(Math.min(Math.max(retryAfter, 0.1), Math.max(0, (giveUp - Date.now()) / 1000))
      * 1000);
  }
}

function fetchClip(labeling, md, side, clip, maxChunk) {
  return new Promise((resolve, reject) => {
    const call = labeling.GetClip({ clip_id: clip.clip_id }, md, { deadline: deadline(30) });
    const chunks = [];
    let first = null;
    let offset = 0;
    let problem = null;
    call.on("data", (msg) => {
      if (first === null) first = msg.clip;
      else if (msg.clip) problem ??= "clip metadata on a message after the first";
      if (Number(msg.offset) !== offset) {
        problem ??= `chunk at offset ${msg.offset}, expected ${offset}`;
      }
      if (msg.data.length > maxChunk) {
        problem ??= `a chunk of ${msg.data.length} bytes, above ${maxChunk}`;
      }
      offset += msg.data.length;
      chunks.push(msg.data);
    });
    call.on("error", (err) => reject(grpcFailure(`clip:${side}`, err)));
    call.on("end", () => {
      const data = Buffer.concat(chunks);
      const sha256 = createHash("sha256").update(data).digest("hex");
      const meta = first ?? {};
      const result = {
        side,
        clip_id: clip.clip_id,
        media_type: meta.media_type ?? null,
        width: meta.width, height: meta.height, fps: meta.fps, frames: meta.frames,
        chunks: chunks.length,
        bytes: data.length,
        size_ok: data.length === Number(meta.size_bytes)
          && Number(meta.size_bytes) === Number(clip.size_bytes),
        sha256_ok: sha256 === meta.sha256 && sha256 === clip.sha256 && sha256 === clip.clip_id,
        webm: data.subarray(0, 4).equals(WEBM_MAGIC),
      };
      if (first === null) problem ??= "the stream's first message carried no clip metadata";
      if (!result.size_ok) {
        problem ??= `${data.length} bytes streamed; metadata says ${meta.size_bytes} `
          + `(stream) and ${clip.size_bytes} (query)`;
      }
      if (!result.sha256_ok) {
        problem ??= `sha256 ${sha256}; metadata says ${meta.sha256} (stream), `
          + `${clip.sha256} (query), clip id ${clip.clip_id}`;
      }
      if (!/^video\/webm(\s*;|$)/.test(result.media_type ?? "")) {
        problem ??= `media type ${JSON.stringify(result.media_type)}, expected video/webm`;
      }
      if (!result.webm) problem ??= "the bytes do not start with a WebM (EBML) header";
      if (problem) reject(new StepError(`clip:${side}`, problem));
      else resolve(result);
    });
  });
}

const RETRY_SUBMIT = new Set([grpc.status.DEADLINE_EXCEEDED, grpc.status.UNAVAILABLE]);

// SubmitLabel as the API's comment says to: a lost reply is retried with the same request id,
// which answers with the stored label (duplicate = true) if the first attempt got through.
async function submit(labeling, md, request, attempts = 3) {
  for (let i = 1; ; i += 1) {
    try {
      return await unary(labeling, "SubmitLabel", request, md, 10);
    } catch (err) {
      if (!RETRY_SUBMIT.has(err.code) || i >= attempts) throw grpcFailure("submit", err);
      await sleep(500 * i);
    }
  }
}

function statusSummary(s) {
  const count = (v) => (v === undefined || v === null ? null : Number(v));
  return {
    phase: s.phase,
    initial_labels: count(s.initial_labels),
    labels_answered: count(s.labels_answered),
    next_label_target: count(s.next_label_target),
    labels: count(s.labels),
    label_budget: count(s.label_budget),
    queries_pending: count(s.queries_pending),
    env_steps: count(s.env_steps),
    start_time: timestampISO(s.start_time ?? s.started_at),
    update_time: timestampISO(s.update_time ?? s.updated_at),
  };
}

function numbers(obj, keys) {
  for (const k of keys) if (obj[k] !== null && obj[k] !== undefined) obj[k] = Number(obj[k]);
  return obj;
}

async function main(out) {
  const opt = options();
  out.target = opt.target;
  const protos = loadPrefdist(opt.protoDir);
  out.proto_files = protos.files;
  const v1 = protos.package;

  // Which of the API's current names the loaded proto/ has (older proto files lack some).
  const def = protos.definition;
  const wanted = {
    "prefdist.v1.LeaseQueryResponse": ["lease_expire_time"],
    "prefdist.v1.Query": ["create_time"],
    "prefdist.v1.GetRunStatusResponse": ["initial_labels", "labels_answered",
      "next_label_target", "start_time", "update_time"],
  };
  out.missing_fields = [];
  for (const [type, names] of Object.entries(wanted)) {
    const have = fieldsOf(def, type);
    for (const n of names) if (!have.has(n)) out.missing_fields.push(`${type}.${n}`);
  }
  const hasServerInfo = "GetServerInfo" in v1.LabelingService.service;
  if (!hasServerInfo) out.missing_fields.push("prefdist.v1.LabelingService.GetServerInfo");

  const creds = opt.tlsCa ? grpc.credentials.createSsl(readFileSync(opt.tlsCa))
    : grpc.credentials.createInsecure();
  const md = new grpc.Metadata();
  md.set("authorization", `Bearer ${opt.token}`);

  out.step = "reflection";
  out.reflection = await discover(opt.target, creds, opt.allowV1alpha);

  const labeling = new v1.LabelingService(opt.target, creds);
  const trainer = new v1.TrainerService(opt.target, creds);
  try {
    out.step = "identity";
    const who = await unary(labeling, "GetIdentity", {}, md).catch((e) => {
      throw grpcFailure("identity", e);
    });
    out.identity = { labeler_id: who.labeler_id, role: who.role };

    let maxChunk = DOCUMENTED_CHUNK_BYTES;
    if (hasServerInfo) {
      out.step = "server_info";
      const info = await unary(labeling, "GetServerInfo", {}, md).catch((e) => {
        throw grpcFailure("server_info", e);
      });
      out.server_info = numbers({ ...info, lease_duration: durationSeconds(info.lease_duration) },
        ["max_message_bytes", "max_concurrent_rpcs", "per_token_concurrent_rpcs",
          "clip_chunk_bytes", "labels_per_query"]);
      if (out.server_info.clip_chunk_bytes > 0) maxChunk = out.server_info.clip_chunk_bytes;
    }

    out.step = "status_before";
    const before = await unary(trainer, "GetRunStatus", {}, md).catch((e) => {
      throw grpcFailure("status_before", e);
    });
    out.status_before = statusSummary(before);

    out.step = "lease";
    const { reply, tries } = await lease(labeling, md, opt.waitS, opt.timeoutS);
    const q = reply.query;
    out.lease = {
      query_id: q.query_id,
      tries,
      lease_expire_time: timestampISO(reply.lease_expire_time ?? reply.lease_expires_at),
      create_time: timestampISO(q.create_time ?? q.created_at),
      task: q.task ? q.task.name : null,
      env_id: q.task ? q.task.env_id : null,
      instructions_chars: q.task ? q.task.instructions.length : 0,
    };
    if (!out.lease.lease_expire_time) throw new StepError("lease", "a leased query without "
      + "its lease expiry time");
    if (!q.left?.clip_id || !q.right?.clip_id) {
      throw new StepError("lease", "a leased query without both clip ids (labeler-role "
        + "callers are offered rendered queries only)");
    }

    out.step = "clips";
    out.clips = [];
    for (const [side, clip] of [["left", q.left], ["right", q.right]]) {
      out.clips.push(await fetchClip(labeling, md, side, clip, maxChunk));
    }
    out.clips_verified = out.clips.length === 2;

    out.step = "submit";
    const request = {
      query_id: q.query_id,
      choice: `CHOICE_${opt.choice.toUpperCase()}`,
      request_id: `label-cycle-node-${randomUUID()}`,
    };
    const stored = await submit(labeling, md, request);
    if (stored.duplicate) {
      throw new StepError("submit", `a fresh request id answered duplicate = true`);
    }
    const label = stored.label;
    out.label = {
      seq: Number(label.seq),
      query_id: label.query_id,
      request_id: label.request_id,
      choice: label.choice,
      labeler_id: label.labeler_id,
      duplicate: stored.duplicate,
    };
    if (label.query_id !== q.query_id || label.request_id !== request.request_id
        || label.choice !== request.choice || label.labeler_id !== who.labeler_id) {
      throw new StepError("submit", `the stored label does not match the request: `
        + JSON.stringify(out.label));
    }
    // The documented retry: the same request id again changes nothing and says so.
    out.step = "resubmit";
    const again = await submit(labeling, md, request);
    out.resubmit = { duplicate: again.duplicate, seq: Number(again.label.seq) };
    if (!again.duplicate || Number(again.label.seq) !== out.label.seq) {
      throw new StepError("resubmit", `resubmitting request id ${request.request_id} answered `
        + JSON.stringify(out.resubmit) + `; expected duplicate = true, seq ${out.label.seq}`);
    }
    out.label_stored = true;

    out.step = "status";
    const after = await unary(trainer, "GetRunStatus", {}, md).catch((e) => {
      throw grpcFailure("status", e);
    });
    out.status = statusSummary(after);
    delete out.step;
    out.ok = true;
  } finally {
    labeling.close();
    trainer.close();
  }
}

const out = { ok: false };
try {
  await main(out);
} catch (err) {
  out.ok = false;
  out.failed_step = err.step ?? out.step ?? "unknown";
  out.error = err.message;
  if (err.code) out.code = err.code;
  delete out.step;
}
process.stdout.write(`${JSON.stringify(out)}\n`);
process.exitCode = out.ok ? 0 : 1;
