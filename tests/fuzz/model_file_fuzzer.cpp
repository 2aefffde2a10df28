// Classifier model files (docs/classifier.md, "Model file"): Classifier::LoadFromBytes, which
// `semmap classify`, `semmap eval` and the server's UploadModel use, down to every backend's
// weights; and a loaded model classifying a small scan, as the server does with an uploaded one.
//
// Input: one mode byte, then bytes. Mode bit 0 clear: the bytes are the model file. Set: they
// are the ModelPayload message, wrapped here in a valid envelope (magic, version 1, checksum), so
// that mutations reach the schema, config and weights behind the checksum.
// Properties: a model that loads classifies the scan (or refuses it with a status), gives one
// class of its schema per point, and saves to a file that loads again.
#include <google/protobuf/stubs/logging.h>

#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_models.h"
#include "fuzz_util.h"
#include "semmap/classifier/pipeline.h"

namespace {

using semmap::fuzz::Check;

// FNV-1a 64 with the given offset basis (the model file's checksum).
uint64_t Fnv1a(const std::string& bytes, uint64_t basis) {
  uint64_t h = basis;
  for (unsigned char c : bytes) {
    h ^= c;
    h *= 1099511628211ull;
  }
  return h;
}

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

// The ModelFile message (classifier/proto/model.proto) around `payload`, field by field in the
// order protobuf writes them.
std::string Envelope(const std::string& payload, uint64_t basis) {
  std::string f;
  f.push_back(0x0D);  // 1: magic, fixed32
  Le(0x4C444D53, 4, &f);
  f.push_back(0x10);  // 2: format_version, varint
  Varint(1, &f);
  f.push_back(0x1A);  // 3: payload, bytes
  Varint(payload.size(), &f);
  f += payload;
  f.push_back(0x21);  // 4: checksum, fixed64
  Le(Fnv1a(payload, basis), 8, &f);
  return f;
}

// The checksum's offset basis this build uses: the standard FNV-1a basis, or the one model
// files were written with before it was corrected. Found once by wrapping the payload of a
// model this build saved both ways.
uint64_t ChecksumBasis() {
  static const uint64_t basis = [] {
    const std::string saved = semmap::fuzz::TinyModelBytes("unary.logistic");
    // Field 3 follows the 5 bytes of field 1 and the 2 of field 2; field 4 is the last 9 bytes.
    Check(saved.size() > 16 && saved[0] == 0x0D && saved[5] == 0x10 && saved[7] == 0x1A,
          "a saved model has the envelope's field order");
    size_t pos = 8;
    uint64_t len = 0;
    for (int shift = 0; pos < saved.size(); shift += 7) {
      const auto b = static_cast<uint8_t>(saved[pos++]);
      len |= uint64_t{b & 0x7Fu} << shift;
      if (!(b & 0x80)) break;
    }
    const std::string payload = saved.substr(pos, len);
    for (uint64_t candidate : {0xcbf29ce484222325ull, 1469598103934665603ull}) {
      if (Envelope(payload, candidate) == saved) return candidate;
    }
    Check(false, "the model checksum is FNV-1a 64 with a known offset basis");
    return uint64_t{0};
  }();
  return basis;
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  // Protobuf logs every string field that is not UTF-8: thousands of lines a second here.
  google::protobuf::SetLogHandler(nullptr);
  ChecksumBasis();
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  std::string bytes(reinterpret_cast<const char*>(data) + 1, size - 1);
  if (data[0] & 1) bytes = Envelope(bytes, ChecksumBasis());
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
  Check(semmap::classifier::Classifier::LoadFromBytes(*saved, "saved").ok(),
        "a saved model does not load");
  return 0;
}
