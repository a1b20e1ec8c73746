// Decodes messages the way the Foxglove app does for ros2msg schemas with cdr encoding:
// @foxglove/rosmsg parses the schema text, @foxglove/rosmsg2-serialization reads the CDR.
// stdin: one JSON object a line, {"schema": "<ros2msg text>", "data": "<base64 CDR>"};
// stdout: the decoded message as JSON, one a line (64-bit integers as strings).
const readline = require("readline");
const { parse } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");

const readers = new Map();
const lines = readline.createInterface({ input: process.stdin });
lines.on("line", (line) => {
  const { schema, data } = JSON.parse(line);
  if (!readers.has(schema)) {
    readers.set(schema, new MessageReader(parse(schema, { ros2: true })));
  }
  const message = readers.get(schema).readMessage(Buffer.from(data, "base64"));
  process.stdout.write(
    JSON.stringify(message, (_, v) =>
      typeof v === "bigint" ? v.toString() : ArrayBuffer.isView(v) ? Array.from(v) : v) + "\n");
});
