// Classifier model files (docs/classifier.md, "Model file"): Classifier::LoadFromBytes, which
// `semmap classify`, `semmap eval` and the server's UploadModel use, down to every backend's
// weights; and a loaded model classifying a small scan, as the server does with an uploaded one.
//
// Input: one mode byte, then bytes. Mode bit 0 clear: the bytes are the model file. Set: they
// are the ModelPayload message, wrapped here in a valid envelope (magic, the version and checksum
// this build writes), so that mutations reach the schema, config and weights behind the checksum.
// Properties: a model that loads classifies the scan (or refuses it with a status), gives one
// class of its schema per point, and saves to a file that loads again.
#include <google/protobuf/stubs/logging.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <string>

#include "fuzz_models.h"
#include "fuzz_util.h"
#include "semmap/classifier/pipeline.h"
#include "semmap/mapstore/fnv1a.h"

namespace {

using semmap::fuzz::Check;

void Varint(uint64_t v, std::string* out) {
  while (v >= 0x80) {
    out->push_back(static_cast<char>((v & 0x7F) | 0x80));
    v >>= 7;
  }
  out->push_back(static_cast<char>(v));
}

void Le(uint64_t v, int n, std::string* out) {
  for (int i = 0; i < n; ++i) out->push_back(static_cast<char>((v >> (8 * i)) & 0xFF));
}

// How this build writes the envelope: its format version and the checksum's offset basis.
struct EnvelopeFormat {
  uint64_t version = 1;
  uint64_t basis = 0;
};

// The ModelFile message (classifier/proto/model.proto) around `payload`, field by field in the
// order protobuf writes them.
std::string Envelope(const std::string& payload, const EnvelopeFormat& format) {
  std::string f;
  f.push_back(0x0D);  // 1: magic, fixed32
  Le(0x4C444D53, 4, &f);
  f.push_back(0x10);  // 2: format_version, varint
  Varint(format.version, &f);
  f.push_back(0x1A);  // 3: payload, bytes
  Varint(payload.size(), &f);
  f += payload;
  f.push_back(0x21);  // 4: checksum, fixed64
  Le(semmap::Fnv1a64(payload, format.basis), 8, &f);
  return f;
}

// Reads a varint at `*pos` of `b`.
uint64_t ReadVarint(const std::string& b, size_t* pos) {
  uint64_t v = 0;
  for (int shift = 0; *pos < b.size() && shift < 64; shift += 7) {
    const auto c = static_cast<uint8_t>(b[(*pos)++]);
    v |= uint64_t{c & 0x7Fu} << shift;
    if (!(c & 0x80)) break;
  }
  return v;
}

// The version and basis of this build's files (the standard FNV-1a basis, or the one version 1
// files were written with before it was corrected): read off a model this build saved, so that
// the wrapped payloads keep reaching the decoder whichever the build writes.
const EnvelopeFormat& BuildFormat() {
  static const EnvelopeFormat format = [] {
    const std::string saved = semmap::fuzz::TinyModelBytes("unary.logistic");
    Check(saved.size() > 16 && saved[0] == 0x0D && saved[5] == 0x10,
          "a saved model has the envelope's field order");
    size_t pos = 6;
    EnvelopeFormat f;
    f.version = ReadVarint(saved, &pos);
    Check(pos < saved.size() && saved[pos] == 0x1A, "the payload follows the version");
    ++pos;
    const uint64_t len = ReadVarint(saved, &pos);
    const std::string payload = saved.substr(pos, len);
    for (uint64_t candidate : {semmap::kFnv1aOffsetBasis, semmap::kFnv1aShortBasis}) {
      f.basis = candidate;
      if (Envelope(payload, f) == saved) return f;
    }
    Check(false, "the model checksum is FNV-1a 64 with a known offset basis");
    return f;
  }();
  return format;
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  // Protobuf logs every string field that is not UTF-8: thousands of lines a second here.
  google::protobuf::SetLogHandler(nullptr);
  BuildFormat();
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  std::string bytes(reinterpret_cast<const char*>(data) + 1, size - 1);
  if (data[0] & 1) bytes = Envelope(bytes, BuildFormat());
  auto model = semmap::classifier::Classifier::LoadFromBytes(bytes, "fuzz model");
  if (!model.ok()) return 0;
  Check(model->trained(), "a loaded model is not trained");

  static const semmap::Scan scan = semmap::fuzz::Unlabelled(semmap::fuzz::GroundScene(48, 3));
  auto result = model->Classify(scan);
  if (result.ok()) {
    const int classes = static_cast<int>(model->schema().size());
    Check(result->labels.size() == scan.size(), "one label per point");
    Check(result->probabilities.rows() == static_cast<Eigen::Index>(scan.size()) &&
              result->probabilities.cols() == classes,
          "points x classes probabilities");
    for (int label : result->labels) Check(label >= -1 && label < classes, "a class of the schema");
  }
  auto saved = model->SaveToBytes();
  Check(saved.ok(), "a loaded model does not save");
  auto reloaded = semmap::classifier::Classifier::LoadFromBytes(*saved, "saved");
  if (!reloaded.ok()) std::fprintf(stderr, "%s\n", reloaded.status().ToString().c_str());
  Check(reloaded.ok(), "a saved model does not load");
  return 0;
}
