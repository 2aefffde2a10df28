// ExportMap on the fixture's maps with content (rpc_harness.h), one request per input.
//
// Input: the serialized ExportMapRequest. Properties: the answer passes CheckStatus; each
// file's chunks are contiguous and end with one last_of_file; an .smap export decodes to the
// map the server holds, node for node.
#include <cstddef>
#include <cstdint>
#include <map>
#include <shared_mutex>
#include <string>

#include "fuzz_util.h"
#include "rpc_harness.h"
#include "semmap/mapstore/map_file.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using semmap::fuzz::Check;
  namespace v1 = ::semmap::v1;
  auto& harness = semmap::fuzz::RpcHarness::Get(/*with_content=*/true);
  v1::ExportMapRequest req;
  if (!req.ParseFromArray(data, static_cast<int>(size))) return -1;
  grpc::ClientContext ctx;
  auto reader = harness.stub()->ExportMap(&ctx, req);
  v1::ExportChunk chunk;
  std::map<std::string, std::string> files;
  std::map<std::string, bool> complete;
  while (reader->Read(&chunk)) {
    Check(!complete[chunk.file_name()], "ExportMap: a chunk after a file's last one");
    std::string& bytes = files[chunk.file_name()];
    Check(chunk.offset() == bytes.size(), "ExportMap: chunks are not contiguous");
    bytes += chunk.data();
    complete[chunk.file_name()] = chunk.last_of_file();
  }
  const grpc::Status s = reader->Finish();
  semmap::fuzz::CheckStatus(s, "ExportMap");
  if (!s.ok()) return 0;
  Check(!files.empty(), "ExportMap: an export without files");
  for (const auto& [name, done] : complete) Check(done, "ExportMap: a file without its end");
  if (req.format() == v1::EXPORT_FORMAT_SMAP) {
    Check(files.size() == 1, "ExportMap: an .smap export of several files");
    auto map = semmap::DecodeMapFile(files.begin()->second);
    Check(map.ok(), "ExportMap: the .smap export does not decode");
    auto entry = harness.registry()->Get(req.map());
    Check(entry.ok(), "ExportMap exported a map that does not exist");
    std::shared_lock lock((*entry)->map_mu);
    Check((*map)->SameContent(*(*entry)->map), "ExportMap: the .smap export is another map");
  }
  return 0;
}
