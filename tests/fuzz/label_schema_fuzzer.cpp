// Label schemas (docs/formats.md, "Label schema"): the JSON that map files, map records, model
// files and CreateMap carry (LabelSchema::FromJson), and the text form of schema files
// (LabelSchema::FromText).
//
// Input: one mode byte (bit 0 clear: JSON, set: text), then the schema. Property: a schema that
// parses writes JSON and text that parse back to the same schema.
#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_util.h"
#include "semmap/mapstore/label_schema.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  using semmap::fuzz::Check;
  const std::string text(reinterpret_cast<const char*>(data) + 1, size - 1);
  auto schema = (data[0] & 1) ? semmap::LabelSchema::FromText(text, "fuzz")
                              : semmap::LabelSchema::FromJson(text);
  if (!schema.ok()) return 0;
  Check(schema->size() >= 1 && schema->size() <= semmap::LabelSchema::kMaxClasses,
        "a schema outside 1..kMaxClasses classes");
  auto from_json = semmap::LabelSchema::FromJson(schema->ToJson());
  Check(from_json.ok(), "ToJson writes JSON that FromJson refuses");
  Check(*from_json == *schema, "the JSON round trip changes the schema");
  auto from_text = semmap::LabelSchema::FromText(schema->ToText(), "other");
  Check(from_text.ok(), "ToText writes text that FromText refuses");
  Check(*from_text == *schema, "the text round trip changes the schema");
  for (const semmap::LabelClass& c : schema->classes()) {
    Check(schema->FindByName(c.name) == c.id, "a class is not found by its name");
  }
  return 0;
}
