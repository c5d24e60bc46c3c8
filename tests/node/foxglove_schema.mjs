// Prints Foxglove's own JSON schema of a message type (from @foxglove/schemas), e.g.
// `node foxglove_schema.mjs CompressedImage`, for tests/test_interop.py to compare with.
import schemas from "@foxglove/schemas/jsonschema.js";

const name = process.argv[2];
if (!(name in schemas)) throw new Error(`no Foxglove schema ${process.argv[2]}`);
console.log(JSON.stringify(schemas[name]));
