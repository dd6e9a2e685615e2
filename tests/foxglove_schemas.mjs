// Foxglove's JSON-schema parser, taken from the published Foxglove Studio bundle
// (@foxglove/studio-base, the module mcap-support/src/parseJsonSchema.ts), run over the
// schemas on stdin: [{"name", "schema", "message"}]. Prints, per schema name, the fields it
// made ({"ok": true, "datatypes": {type: ["field:type[]", ...]}, "message": postprocessed})
// or the error it threw ({"ok": false, "error"}).
//   STUDIO_INDEX_JS=.../package/assets/index.js node foxglove_schemas.mjs < schemas.json
import { readFileSync } from "node:fs";

const MARK = "// CONCATENATED MODULE: ../mcap-support/src/parseJsonSchema.ts";
const bundle = readFileSync(process.env.STUDIO_INDEX_JS, "utf8");
const start = bundle.indexOf(MARK);
if (start < 0) throw new Error("parseJsonSchema.ts is not in this bundle");
const ends = ["\n// EXTERNAL MODULE", "\n;// CONCATENATED MODULE"]
  .map((m) => bundle.indexOf(m, start + MARK.length))
  .filter((i) => i > 0);
const source = bundle.slice(start, Math.min(...ends));
// The module's one import, @protobufjs/base64, stood in for by Node's own decoder.
const base64 = {
  length: (text) => Buffer.from(text, "base64").length,
  decode: (text, buffer, offset) => {
    const bytes = Buffer.from(text, "base64");
    buffer.set(bytes, offset);
    return bytes.length;
  },
};
const parseJsonSchema = new Function("base64", `${source}\nreturn parseJsonSchema;`)(base64);

const out = {};
for (const { name, schema, message } of JSON.parse(readFileSync(0, "utf8"))) {
  try {
    const { datatypes, postprocessValue } = parseJsonSchema(schema, name);
    const fields = {};
    for (const [type, { definitions }] of datatypes) {
      fields[type] = definitions.map((f) => `${f.name}:${f.type}${f.isArray ? "[]" : ""}`);
    }
    const processed = message === undefined ? null : postprocessValue(structuredClone(message));
    out[name] = { ok: true, datatypes: fields, message: processed };
  } catch (error) {
    out[name] = { ok: false, error: String(error.message ?? error) };
  }
}
console.log(JSON.stringify(out, (_, v) => (v instanceof Uint8Array ? Array.from(v) : v)));
