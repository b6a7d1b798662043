// Rhubarb Lip Sync on a corpus-layout folder, for comparison (run by hand; not project code).
//
// Uses the WebAssembly port of Rhubarb on npm (rhubarb-lip-sync-wasm, MIT; pocketsphinx inside),
// given each clip's transcript, and writes Rhubarb's JSON per clip, which
// ../shared/tools/score.py scores:
//
//   npm install --prefix build/rhubarb rhubarb-lip-sync-wasm@0.1.8
//   node benchmarks/rhubarb_reference.mjs build/rhubarb ../shared/data/real_dev build/rhubarb/tracks
//   python ../shared/tools/score.py ../shared/data/real_dev build/rhubarb/tracks --group-by label_source
//
// The clips must be 16 kHz mono 16-bit PCM WAV (the layout's own format).
import fs from "fs";
import path from "path";
import { pathToFileURL } from "url";

const [prefix, dir, out] = process.argv.slice(2);
if (!out) {
  console.error("usage: node rhubarb_reference.mjs NPM_PREFIX CORPUS_DIR OUT_DIR");
  process.exit(2);
}
const { Rhubarb } = await import(
  pathToFileURL(path.join(prefix, "node_modules/rhubarb-lip-sync-wasm/dist/index.js")).href);

function pcmOf(file) {
  const wav = fs.readFileSync(file);
  const fmt = (off) => wav.toString("ascii", off, off + 4);
  for (let off = 12; off + 8 <= wav.length; off += 8 + wav.readUInt32LE(off + 4)) {
    if (fmt(off) === "fmt ") {
      const channels = wav.readUInt16LE(off + 10), rate = wav.readUInt32LE(off + 12), bits = wav.readUInt16LE(off + 22);
      if (channels !== 1 || rate !== 16000 || bits !== 16)
        throw new Error(`${file}: ${channels} channels, ${rate} Hz, ${bits} bit; Rhubarb's port takes 16 kHz mono 16-bit`);
    }
    if (fmt(off) === "data") return wav.subarray(off + 8, off + 8 + wav.readUInt32LE(off + 4));
  }
  throw new Error(`${file}: no data chunk`);
}

fs.mkdirSync(out, { recursive: true });
const rows = fs.readFileSync(path.join(dir, "manifest.tsv"), "utf8").trim().split("\n");
const ids = rows.slice(1).map((l) => l.split("\t")[rows[0].split("\t").indexOf("id")]);
for (const id of ids) {
  const pcm = pcmOf(path.join(dir, `${id}.wav`));
  const text = fs.readFileSync(path.join(dir, `${id}.txt`), "utf8").trim();
  const t0 = process.hrtime.bigint();
  const r = await Rhubarb.getLipSync(Buffer.from(pcm), { dialogText: text });
  const ms = Number(process.hrtime.bigint() - t0) / 1e6;
  fs.writeFileSync(path.join(out, `${id}.json`), JSON.stringify({
    metadata: { soundFile: `${id}.wav`, duration: pcm.length / 32000 }, mouthCues: r.mouthCues }));
  process.stdout.write(`${id}\t${r.mouthCues.length} cues\t${(pcm.length / 32000).toFixed(2)} s\t${ms.toFixed(0)} ms\n`);
}
