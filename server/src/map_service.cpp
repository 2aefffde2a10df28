#include "map_service.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <random>

#include "grpc_status.h"
#include "plan_service.h"
#include "semmap/convert/convert.h"
#include "semmap/convert/plan.h"
#include "semmap/mapstore/export.h"
#include "semmap/mapstore/map_file.h"
#include "semmap/server/retry_after.h"
#include "traversable_rpc.h"

namespace semmap::server {

using convert::MapOptionsFromProto;
using convert::MapOptionsToProto;
using convert::MapStoreUsageToProto;
using convert::SchemaToProto;
using convert::SizeField;
using convert::StoreUsageToProto;
using convert::ValidateNewMapName;
using convert::VoxelStateToProto;

namespace {

grpc::Status Invalid(const std::string& m) {
  return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, m);
}

int DepthOf(uint32_t d) { return d == 0 ? kTreeDepth : static_cast<int>(d); }

}  // namespace

ServiceLimits ServiceLimitsOf(const ServerOptions& o) {
  ServiceLimits limits;
  limits.ingest.max_points_per_block = static_cast<size_t>(o.max_points_per_block);
  limits.ingest.max_points_per_scan = static_cast<size_t>(o.max_points_per_scan);
  limits.ingest.max_scan_ray_voxels = static_cast<uint64_t>(o.max_scan_ray_voxels);
  limits.ingest.max_scan_map_bytes = static_cast<uint64_t>(o.max_scan_map_bytes);
  limits.max_region_page = o.max_region_page;
  limits.classify.max_points_per_block = static_cast<size_t>(o.max_points_per_block);
  limits.classify.max_points_per_call = static_cast<size_t>(o.max_classify_points);
  limits.classify.max_concurrent = o.max_concurrent_classify;
  limits.classify.max_model_bytes = static_cast<size_t>(o.max_model_bytes);
  limits.max_inflight_bytes = static_cast<uint64_t>(o.max_inflight_bytes);
  limits.max_stream_bytes = static_cast<uint64_t>(o.max_stream_bytes);
  limits.max_answer_bytes = static_cast<uint64_t>(o.max_answer_bytes);
  limits.stream_idle_timeout_s = o.stream_idle_timeout_s;
  limits.stream_timeout_s = o.stream_timeout_s;
  limits.max_concurrent_ingest = o.max_concurrent_ingest;
  limits.max_concurrent_plan = o.max_concurrent_plan;
  limits.max_concurrent_traversable = o.max_concurrent_traversable;
  limits.max_concurrent_region = o.max_concurrent_region;
  limits.max_concurrent_export = o.max_concurrent_export;
  limits.max_concurrent_upload = o.max_concurrent_upload;
  return limits;
}

MapServiceImpl::CallScope::CallScope(MapServiceImpl* s, const grpc::ServerContext* ctx) : s_(s) {
  {
    std::lock_guard<std::mutex> lock(s_->calls_mu_);
    ++s_->calls_;
  }
  if (s_->calls_tracker_ != nullptr && ctx != nullptr) call_ = s_->calls_tracker_->Find(ctx);
  if (call_) log_.emplace(&call_->fields);
}

MapServiceImpl::CallScope::~CallScope() {
  log_.reset();
  std::lock_guard<std::mutex> lock(s_->calls_mu_);
  if (--s_->calls_ == 0) s_->calls_cv_.notify_all();
}

bool MapServiceImpl::WaitForCalls(std::chrono::system_clock::time_point deadline) {
  std::unique_lock<std::mutex> lock(calls_mu_);
  return calls_cv_.wait_until(lock, deadline, [&] { return calls_ == 0; });
}

grpc::Status MapServiceImpl::Refuse() const {
  return grpc::Status(grpc::StatusCode::UNAVAILABLE, "the server is shutting down");
}

grpc::Status MapServiceImpl::Authorize(grpc::ServerContext* ctx, Rpc rpc, std::string_view subject,
                                       Caller* caller) const {
  const RpcRule& rule = RuleFor(rpc);
  if (calls_tracker_ != nullptr && rule.target == MapTarget::kNamed) {
    calls_tracker_->NoteMap(ctx, subject);
  }
  StatusOr<Caller> who = Caller::Unrestricted();
  if (auth_ != nullptr) {
    const auto range = ctx->client_metadata().equal_range("authorization");
    std::string_view value;
    const std::string_view* header = nullptr;
    if (range.first != range.second) {
      value = std::string_view(range.first->second.data(), range.first->second.size());
      header = &value;
    }
    if (header != nullptr && std::next(range.first) != range.second) {
      who = Status::Unauthenticated("the call carries more than one authorization metadata");
    } else {
      who = auth_->Authorize(header, rpc, subject);
    }
  }
  // Admin calls are logged whoever makes them; a refused call of any scope too (a token used
  // beyond its rights, or a guess). The log line names the token, never its value.
  if (rule.scope == Scope::kAdmin || !who.ok()) {
    // A context that belongs to no call (a handler driven in-process, as the fuzz targets do)
    // has no peer to ask.
    std::string peer = "an in-process caller";
    if (ctx->c_call() != nullptr) {
      peer = ctx->peer();
      const auto ac = ctx->auth_context();
      const auto cn =
          ac ? ac->FindPropertyValues("x509_common_name") : std::vector<grpc::string_ref>{};
      if (!cn.empty()) peer += " cert CN " + Quoted(std::string_view(cn[0].data(), cn[0].size()));
    }
    const std::string what =
        std::string(rule.name) + (subject.empty() ? "" : " " + Quoted(subject));
    if (who.ok()) {
      spdlog::info("admin call {} by token '{}' from {}", what, who->token_name(), peer);
    } else {
      spdlog::warn("refused {} from {}: {}", what, peer, who.status().ToString());
    }
  }
  if (!who.ok()) return ToGrpcStatus(who.status());
  if (caller != nullptr) *caller = *who;
  return grpc::Status::OK;
}

void MapServiceImpl::HideUnreadable(const Caller& caller, v1::ModelInfo* model) {
  auto* maps = model->mutable_used_by_maps();
  maps->erase(std::remove_if(maps->begin(), maps->end(),
                             [&](const std::string& m) { return !caller.MayRead(m); }),
              maps->end());
}

void MapServiceImpl::HideUnreadable(const Caller& caller, v1::MapInfo* map) {
  if (map->has_model()) HideUnreadable(caller, map->mutable_model());
}

void MapServiceImpl::FillInfo(const MapEntry& e, v1::MapInfo* out) const {
  out->set_name(e.name);
  MapOptionsToProto(e.options, out->mutable_config());
  SchemaToProto(e.options.schema, out->mutable_schema());
  out->set_created_unix_s(static_cast<double>(e.created_unix_ms) / 1000.0);
  if (!e.model.empty()) {
    out->mutable_config()->set_model(e.model);
    auto m = registry_->models()->Info(e.model);
    if (m.ok()) {
      FillModelInfo(*m, out->mutable_model());
    } else {
      out->mutable_model()->set_name(e.model);
    }
  }
  {
    std::lock_guard<std::mutex> s(e.state_mu);
    out->set_scans_acknowledged(e.acked_seq);
    out->set_scans_integrated(e.integrated_seq);
    out->set_scans_failed(e.failed);
  }
  // The store's view: what the map holds by kind and which raw scans are retained.
  auto stored = registry_->store()->GetMap(e.name);
  if (stored.ok()) MapStoreUsageToProto(*stored, out->mutable_store());
  if (!e.lost_scans.empty()) {
    out->set_scans_lost(e.lost_scans.size());
    for (size_t i = 0; i < e.lost_scans.size() && i < 1000; ++i) {
      out->add_lost_seqs(e.lost_scans[i].seq);
    }
    out->set_loss_reason(e.loss_reason);
  }
  if (!e.unavailable.ok()) {  // no map in memory: nothing more to report
    out->set_unavailable(true);
    out->set_unavailable_reason(e.unavailable.message());
    return;
  }
  std::shared_lock lock(e.map_mu);
  const MemoryUsage m = e.map->Memory();
  out->set_tiles(static_cast<uint32_t>(e.map->NumTiles()));
  out->set_nodes(m.num_nodes);
  out->set_memory_bytes(m.bytes);
}

grpc::Status MapServiceImpl::CreateMap(grpc::ServerContext* ctx, const v1::CreateMapRequest* req,
                                       v1::MapInfo* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kCreateMap, req->name()); !denied.ok()) return denied;
  Status s = ValidateNewMapName(req->name());
  if (!s.ok()) return ToGrpcStatus(s.WithContext("name"));
  if (!req->has_config()) return Invalid("config is required");
  auto options = MapOptionsFromProto(req->config());
  if (!options.ok()) return ToGrpcStatus(options.status());
  auto entry = registry_->CreateMap(req->name(), *options, req->config().model());
  if (!entry.ok()) return ToGrpcStatus(entry.status());
  spdlog::info("created map '{}' ({} m, schema {}{})", req->name(), options->resolution_m,
               options->schema.name(),
               req->config().model().empty() ? "" : ", model " + req->config().model());
  FillInfo(**entry, resp);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::GetMap(grpc::ServerContext* ctx, const v1::GetMapRequest* req,
                                    v1::MapInfo* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  Caller caller = Caller::Unrestricted();
  if (auto denied = Authorize(ctx, Rpc::kGetMap, req->name(), &caller); !denied.ok()) return denied;
  // Unavailable maps too: their info says why.
  auto entry = registry_->GetAny(req->name());
  if (!entry.ok()) return ToGrpcStatus(entry.status());
  FillInfo(**entry, resp);
  HideUnreadable(caller, resp);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::ListMaps(grpc::ServerContext* ctx, const v1::ListMapsRequest*,
                                      v1::ListMapsResponse* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  Caller caller = Caller::Unrestricted();
  if (auto denied = Authorize(ctx, Rpc::kListMaps, "", &caller); !denied.ok()) return denied;
  return ListMapsAs(caller, resp);
}

grpc::Status MapServiceImpl::ListMapsAs(const Caller& caller, v1::ListMapsResponse* resp) {
  const CallScope scope(this);
  if (shutting_down_) return Refuse();
  for (const auto& e : registry_->List()) {
    if (!caller.MayRead(e->name)) continue;  // a map it may not read is not listed at all
    FillInfo(*e, resp->add_maps());
    HideUnreadable(caller, resp->mutable_maps(resp->maps_size() - 1));
  }
  // The store's totals count every map, so only a caller that may read them all learns them.
  if (caller.MayReadEveryMap()) {
    auto usage = registry_->store()->Usage();
    if (!usage.ok()) return ToGrpcStatus(usage.status().WithContext("the store's size"));
    const RegistryOptions& o = registry_->options();
    StoreUsageToProto(*usage, o.journal_retention_bytes, o.journal_retention_age_s,
                      resp->mutable_store());
  }
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::DeleteMap(grpc::ServerContext* ctx, const v1::DeleteMapRequest* req,
                                       v1::DeleteMapResponse*) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kDeleteMap, req->name()); !denied.ok()) return denied;
  Status s = registry_->DeleteMap(req->name());
  if (s.ok()) spdlog::info("deleted map '{}'", req->name());
  return ToGrpcStatus(s);
}

grpc::Status MapServiceImpl::IngestScan(grpc::ServerContext* ctx,
                                        grpc::ServerReader<v1::IngestScanChunk>* reader,
                                        v1::IngestScanResponse* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  // The token is checked before anything is read, the map as soon as the header names it.
  Caller caller = Caller::Unrestricted();
  if (auto denied = Authorize(ctx, Rpc::kIngestScan, "", &caller); !denied.ok()) return denied;
  const SlotHold slot(&ingest_slots_);
  if (!slot.held()) {
    return Refused(ctx, NoFreeSlot("IngestScan", ingest_slots_, "--max-concurrent-ingest"), true);
  }
  auto watch = watchdog_.Start(ctx, "IngestScan");
  v1::IngestScanChunk chunk;
  if (!reader->Read(&chunk)) {
    if (watch->expired()) return watch->Expired();
    return Invalid("empty stream: the scan header is missing");
  }
  watch->Touch();
  if (!chunk.has_header()) return Invalid("the first message must be the scan header");
  if (calls_tracker_ != nullptr) calls_tracker_->NoteMap(ctx, chunk.header().map());
  Status permit = caller.PermitMap("IngestScan", chunk.header().map());
  if (!permit.ok()) return ToGrpcStatus(permit.WithContext("header.map"));
  auto entry = registry_->Get(chunk.header().map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("header.map"));
  // A full queue is answered now, before the client sends the points.
  Status room = registry_->CheckQueueRoom();
  if (!room.ok()) return Refused(ctx, room, true);
  ScanAssembler assembler((*entry)->options, limits_.ingest);
  Status s = assembler.AddHeader(chunk.header());
  if (!s.ok()) return ToGrpcStatus(s);
  // The scan's memory, taken from the byte budget as it arrives (all of it at once when the
  // header announces the count).
  ByteReservation bytes(&inflight_, limits_.max_stream_bytes, "IngestScan", "--max-stream-bytes");
  bool retryable = false;
  s = bytes.GrowTo(chunk.header().num_points() * assembler.BytesPerPoint(), &retryable);
  if (!s.ok()) return Refused(ctx, s, retryable);
  while (reader->Read(&chunk)) {
    watch->Touch();
    if (ctx->IsCancelled()) {
      return grpc::Status(grpc::StatusCode::CANCELLED, "the client cancelled the scan");
    }
    if (chunk.has_header()) return ToGrpcStatus(assembler.AddHeader(chunk.header()));
    const uint64_t values =
        static_cast<uint64_t>(std::max(chunk.points().xyz_size(), chunk.points().xyz_f64_size()));
    s = bytes.GrowTo((assembler.points_received() + values / 3) * assembler.BytesPerPoint(),
                     &retryable);
    if (!s.ok()) return Refused(ctx, s, retryable);
    s = assembler.AddBlock(chunk.points());
    if (!s.ok()) return ToGrpcStatus(s);
  }
  if (watch->expired()) return watch->Expired();
  watch->Stop();
  // The stream ended: either the client finished it (WritesDone) or it went away. A client that
  // disconnects mid-stream leaves nothing behind.
  if (ctx->IsCancelled()) {
    return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away mid-scan");
  }
  auto scan = assembler.Finish();
  if (!scan.ok()) return ToGrpcStatus(scan.status());
  if (ctx->IsCancelled() || std::chrono::system_clock::now() > ctx->deadline()) {
    return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED,
                        "the call's deadline passed before the scan was journaled");
  }
  const bool classify = !(*entry)->model.empty() && NeedsClassification(*scan);
  const uint64_t unmapped = scan->unmapped_labels;
  auto r = registry_->Ingest(*entry, assembler.client_scan_id(), std::move(*scan));
  if (!r.ok()) {
    // The retry hint only where a retry can succeed: a full queue drains in moments; a store
    // that is recovering from a failed write (a full disk) may take writes again later; a store
    // stopped after a failed sync does not until a restart (no hint).
    if (r.status().code() == StatusCode::kResourceExhausted) {
      ctx->AddTrailingMetadata(kRetryAfterMsKey, "500");
    } else if (r.status().code() == StatusCode::kIoError &&
               registry_->store()->Health().writes == StoreWrites::kRecovering) {
      ctx->AddTrailingMetadata(kRetryAfterMsKey, "5000");
    }
    return ToGrpcStatus(r.status());
  }
  if (calls_tracker_ != nullptr) calls_tracker_->Note(ctx, "seq", static_cast<int64_t>(r->seq));
  resp->set_seq(r->seq);
  resp->set_duplicate(r->duplicate);
  resp->set_points_received(assembler.points_received());
  resp->set_points_unmapped_label(unmapped);
  if (classify) resp->set_classified_by((*entry)->model);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::GetScanStatus(grpc::ServerContext* ctx,
                                           const v1::GetScanStatusRequest* req,
                                           v1::ScanStatus* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kGetScanStatus, req->map()); !denied.ok()) return denied;
  auto entry = registry_->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  uint64_t seq = 0;
  if (req->which_case() == v1::GetScanStatusRequest::kSeq) {
    seq = req->seq();
  } else if (req->which_case() == v1::GetScanStatusRequest::kClientScanId) {
    auto found = registry_->store()->FindScanId(req->map(), req->client_scan_id());
    if (!found.ok()) return ToGrpcStatus(found.status());
    if (!*found) {
      // An acknowledged scan the store lost: the store's DATA_LOSS for its number says so.
      for (const LostScan& l : (*entry)->lost_scans) {
        if (l.client_scan_id == req->client_scan_id()) {
          return ToGrpcStatus(registry_->ScanStateOf(*entry, l.seq).status());
        }
      }
      return grpc::Status(grpc::StatusCode::NOT_FOUND,
                          "no scan '" + req->client_scan_id() + "' in map '" + req->map() + "'");
    }
    seq = **found;
  } else {
    return Invalid("give seq or client_scan_id");
  }
  auto state = registry_->ScanStateOf(*entry, seq);
  if (!state.ok()) return ToGrpcStatus(state.status());
  resp->set_seq(seq);
  resp->set_client_scan_id(req->client_scan_id());
  switch (state->status) {
    case ScanStatus::kQueued:
      resp->set_state(v1::ScanStatus::STATE_QUEUED);
      break;
    case ScanStatus::kIntegrated:
      resp->set_state(v1::ScanStatus::STATE_INTEGRATED);
      break;
    case ScanStatus::kFailed:
      resp->set_state(v1::ScanStatus::STATE_FAILED);
      resp->set_failure_reason(state->reason);
      break;
  }
  resp->set_points_used(state->points_used);
  resp->set_points_dropped_nonfinite(state->points_dropped);
  resp->set_points_dropped_unlabelled(state->points_unlabelled);
  resp->set_points_unmapped_label(state->points_unmapped_label);
  auto stored = registry_->store()->GetMap(req->map());
  if (!stored.ok()) return ToGrpcStatus(stored.status());
  // Lost scans answered DATA_LOSS above, so the raw scan is there unless retention removed it.
  const bool retained = seq > stored->pruned_seq;
  resp->set_raw_retained(retained);
  if (!(*entry)->model.empty()) {
    if (retained) {
      // Whether the scan came without labels is in its journal entry (states written before
      // labelled_by_model existed do not say).
      auto journaled = registry_->store()->GetScan(req->map(), seq);
      if (!journaled.ok()) return ToGrpcStatus(journaled.status());
      if (NeedsClassification(journaled->scan)) resp->set_classified_by((*entry)->model);
    } else if (state->labelled_by_model) {
      resp->set_classified_by((*entry)->model);
    }
  }
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::QueryPoints(grpc::ServerContext* ctx,
                                         const v1::QueryPointsRequest* req,
                                         v1::QueryPointsResponse* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kQueryPoints, req->map()); !denied.ok()) return denied;
  return QueryPointsOn(*req, {ctx, [ctx] { return ctx->IsCancelled(); }}, resp);
}

grpc::Status MapServiceImpl::QueryPointsOn(const v1::QueryPointsRequest& request,
                                           const CallContext& call, v1::QueryPointsResponse* resp) {
  const CallScope scope(this);
  if (shutting_down_) return Refuse();
  const v1::QueryPointsRequest* req = &request;
  auto entry = registry_->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  if (req->xyz_size() % 3 != 0) return Invalid("xyz must hold x,y,z triples");
  if (req->depth() > static_cast<uint32_t>(kTreeDepth)) return Invalid("depth must be 0..16");
  const size_t n = req->xyz_size() / 3;
  if (n > 1'000'000) return Invalid("at most 1,000,000 points per QueryPoints call");
  const int depth = DepthOf(req->depth());
  auto top_labels = SizeField(req->top_labels(), 3, 32, "top_labels");
  if (!top_labels.ok()) return ToGrpcStatus(top_labels.status());
  const int top = static_cast<int>(*top_labels);
  // The answer's size, checked before the work (its fixed part) and as it grows (the labels):
  // per point about 12 bytes of state, occupancy, argmax, entropy, depth and label count, and up
  // to 6 per label.
  const uint64_t max_answer = limits_.max_answer_bytes;
  auto too_big = [&](uint64_t bytes) {
    return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                        "the QueryPoints answer for " + std::to_string(n) + " points and " +
                            std::to_string(top) + " top_labels would exceed " +
                            std::to_string(bytes) + " bytes; the limit is " +
                            std::to_string(max_answer) +
                            " (--max-answer-bytes): ask for fewer points or labels per call");
  };
  constexpr uint64_t kFixedBytesPerPoint = 12, kBytesPerLabel = 6;
  if (n * kFixedBytesPerPoint > max_answer) return too_big(n * kFixedBytesPerPoint);
  resp->set_top_labels(top);
  // The fixed fields are written in place (one resize each, no per-point growth); the labels
  // are appended, about `top` per labelled point.
  const int count = static_cast<int>(n);
  resp->mutable_state()->Resize(count, v1::VOXEL_STATE_UNKNOWN);
  resp->mutable_occupancy()->Resize(count, 0.0f);
  resp->mutable_argmax()->Resize(count, -1);
  resp->mutable_entropy()->Resize(count, 0.0f);
  resp->mutable_depth()->Resize(count, 0);
  resp->mutable_label_counts()->Resize(count, 0);
  int* state_out = resp->mutable_state()->mutable_data();
  float* occupancy_out = resp->mutable_occupancy()->mutable_data();
  int32_t* argmax_out = resp->mutable_argmax()->mutable_data();
  float* entropy_out = resp->mutable_entropy()->mutable_data();
  uint32_t* depth_out = resp->mutable_depth()->mutable_data();
  uint32_t* counts_out = resp->mutable_label_counts()->mutable_data();
  auto* label_ids = resp->mutable_label_ids();
  auto* label_probs = resp->mutable_label_probs();
  label_ids->Reserve(std::min(count, 1 << 16) * top);
  label_probs->Reserve(std::min(count, 1 << 16) * top);
  uint64_t labels = 0;
  grpc::Status stopped = grpc::Status::OK;
  // The points' tiles resident while they are read (a no-op without a memory budget).
  auto pin = registry_->PinResident(*entry, [&](const SemanticMap& m) {
    return TilesToReadAtPoints(m, req->xyz().data(), n, depth);
  });
  if (!pin.ok()) return ToGrpcStatus(pin.status());
  const MapEntry& e = **entry;
  // Between two tiles of a scan too, when the points read one whole-scan state.
  uint64_t seq = 0;
  const std::shared_lock lock = LockToReadPoints(e, req->xyz().data(), n, depth, &seq);
  const int classes = static_cast<int>(e.map->schema().size());
  // The kept labels of one point, best first: a selection into `top` slots in one pass over the
  // classes (a point's answer has one row of schema().size() probabilities).
  std::vector<int> best(static_cast<size_t>(top));
  // Points that share an answer (one voxel, or voxels of the same values) share its `probs`
  // (PointAnswer): the labels kept for the last answers are remembered by that pointer, one
  // per slot (the answers' rows of probabilities are consecutive, so a slot is a row number),
  // and a point of one of them copies the labels written for the first instead of selecting
  // them again.
  struct Kept {
    const float* probs = nullptr;
    int first = 0;  // in label_ids / label_probs
    int count = 0;
  };
  constexpr size_t kKeptSlots = 256;
  std::vector<Kept> kept_of(std::max<size_t>(1, std::min(kKeptSlots, n)));
  resp->set_integrated_seq(seq);  // the state the answers come from, exactly
  const Status looked_up =
      e.map->QueryBatch(req->xyz().data(), n, depth, [&](size_t i, const PointAnswer& v) {
        if ((i & 1023) == 0) {
          if (call.cancelled()) {
            stopped = grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
            return false;
          }
          const uint64_t bytes = n * kFixedBytesPerPoint + labels * kBytesPerLabel;
          if (bytes > max_answer) {
            stopped = too_big(bytes);
            return false;
          }
        }
        state_out[i] = VoxelStateToProto(v.state);
        occupancy_out[i] = static_cast<float>(v.occupancy);
        argmax_out[i] = v.argmax;
        entropy_out[i] = static_cast<float>(v.entropy);
        depth_out[i] = static_cast<uint32_t>(v.depth);
        if (v.probs == nullptr || top <= 0) return true;
        // The labels of positive probability, by probability descending and class ascending
        // among equals: classes come in ascending order, so a class goes after every kept one
        // of at least its probability.
        const float* probs = v.probs;
        Kept& memo = kept_of[(reinterpret_cast<uintptr_t>(probs) / (sizeof(float) * classes)) %
                             kept_of.size()];
        if (memo.probs == probs) {
          counts_out[i] = static_cast<uint32_t>(memo.count);
          for (int k = 0; k < memo.count; ++k) {
            const uint32_t id = label_ids->Get(memo.first + k);
            const float p = label_probs->Get(memo.first + k);
            label_ids->Add(id);
            label_probs->Add(p);
          }
          labels += static_cast<uint64_t>(memo.count);
          return true;
        }
        int kept = 0;
        for (int k = 0; k < classes; ++k) {
          const float p = probs[k];
          if (!(p > 0) || (kept == top && !(p > probs[best[kept - 1]]))) continue;
          int j = kept < top ? kept++ : top - 1;
          for (; j > 0 && p > probs[best[j - 1]]; --j) best[j] = best[j - 1];
          best[j] = k;
        }
        counts_out[i] = static_cast<uint32_t>(kept);
        memo = Kept{probs, label_ids->size(), kept};
        for (int k = 0; k < kept; ++k) {
          label_ids->Add(static_cast<uint32_t>(best[k]));
          label_probs->Add(probs[best[k]]);
        }
        labels += static_cast<uint64_t>(kept);
        return true;
      });
  if (!looked_up.ok()) return ToGrpcStatus(looked_up);
  if (!stopped.ok()) return stopped;
  const uint64_t bytes = n * kFixedBytesPerPoint + labels * kBytesPerLabel;
  if (bytes > max_answer) return too_big(bytes);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::QueryRegion(grpc::ServerContext* ctx,
                                         const v1::QueryRegionRequest* req,
                                         grpc::ServerWriter<v1::QueryRegionPage>* writer) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kQueryRegion, req->map()); !denied.ok()) return denied;
  v1::QueryRegionPage p;
  bool broken = false;
  int in_page = 0, page = 0;
  uint64_t seq = 0;
  auto flush = [&](bool last) {
    p.set_last(last);
    p.set_integrated_seq(seq);
    if (!writer->Write(p)) broken = true;
    p.Clear();
    in_page = 0;
  };
  grpc::Status s = QueryRegionOn(
      *req, {ctx, [ctx] { return ctx->IsCancelled(); }},
      [&](const VoxelInfo& v) {
        p.add_center(v.center_m.x());
        p.add_center(v.center_m.y());
        p.add_center(v.center_m.z());
        p.add_size(static_cast<float>(v.size_m));
        p.add_state(VoxelStateToProto(v.state));
        p.add_occupancy(static_cast<float>(v.occupancy));
        p.add_argmax(v.argmax);
        p.add_argmax_prob(v.argmax >= 0 ? v.probs[v.argmax] : 0.0f);
        if (++in_page == page) flush(false);
        return !broken;
      },
      &page, &seq);
  if (!s.ok()) return s;
  if (broken) return grpc::Status(grpc::StatusCode::CANCELLED, "the region query was cancelled");
  flush(true);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::QueryRegionOn(const v1::QueryRegionRequest& request,
                                           const CallContext& call,
                                           const std::function<bool(const VoxelInfo&)>& visit,
                                           int* page_size_out, uint64_t* seq) {
  const CallScope scope(this);
  if (shutting_down_) return Refuse();
  const v1::QueryRegionRequest* req = &request;
  const SlotHold slot(&region_slots_);
  if (!slot.held()) {
    return Refused(call.grpc, NoFreeSlot("QueryRegion", region_slots_, "--max-concurrent-region"),
                   true);
  }
  auto entry = registry_->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  if (req->depth() > static_cast<uint32_t>(kTreeDepth)) return Invalid("depth must be 0..16");
  auto page_size = SizeField(req->page_size(), 10'000, limits_.max_region_page, "page_size");
  if (!page_size.ok()) return ToGrpcStatus(page_size.status());
  *page_size_out = static_cast<int>(*page_size);
  BoxQuery q;
  q.min_m = Eigen::Vector3d(req->min().x(), req->min().y(), req->min().z());
  q.max_m = Eigen::Vector3d(req->max().x(), req->max().y(), req->max().z());
  if ((q.max_m - q.min_m).minCoeff() <= 0) {
    return Invalid("the box is empty or inverted: max must exceed min on every axis");
  }
  q.depth = DepthOf(req->depth());
  q.want_free = !req->exclude_free();
  q.want_occupied = !req->exclude_occupied();
  q.class_id = req->has_class_id() ? req->class_id() : -1;
  q.min_class_prob = req->min_class_prob();
  auto pin = registry_->PinResident(*entry, [&q](const SemanticMap& m) {
    return TilesToReadInBox(m, q.min_m, q.max_m, q.depth);
  });
  if (!pin.ok()) return ToGrpcStatus(pin.status());
  const MapEntry& e = **entry;
  // One consistent snapshot: the voxels are visited (and pages built) under one shared lock,
  // between two runs of a scan too when the box's tiles are all applied or all pending.
  const std::shared_lock lock = LockToReadBox(e, q, seq);
  bool cancelled = false;
  uint64_t visited = 0;
  Status s = e.map->ForEachVoxel(q, [&](const VoxelInfo& v) {
    // IsCancelled polls the completion queue (a system call or more): once a voxel made the
    // walk spend most of its time in the kernel and hold the shared lock many times longer.
    if ((visited++ & 1023) == 0 && (call.cancelled() || shutting_down_)) {
      cancelled = true;
      return false;
    }
    return visit(v);
  });
  if (!s.ok()) return ToGrpcStatus(s);
  if (cancelled) return grpc::Status(grpc::StatusCode::CANCELLED, "the region query was cancelled");
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::ExportMap(grpc::ServerContext* ctx, const v1::ExportMapRequest* req,
                                       grpc::ServerWriter<v1::ExportChunk>* writer) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kExportMap, req->map()); !denied.ok()) return denied;
  const SlotHold slot(&export_slots_);
  if (!slot.held())
    return Refused(ctx, NoFreeSlot("ExportMap", export_slots_, "--max-concurrent-export"), true);
  auto entry = registry_->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  if (req->depth() > static_cast<uint32_t>(kTreeDepth)) return Invalid("depth must be 0..16");
  // Written to a private temporary folder, then streamed; the folder is removed afterwards.
  std::error_code ec;
  const auto dir = std::filesystem::temp_directory_path() /
                   ("semmap-export-" + std::to_string(std::random_device{}()));
  std::filesystem::create_directories(dir, ec);
  if (ec) return grpc::Status(grpc::StatusCode::INTERNAL, "cannot create a temporary folder");
  struct Cleanup {
    std::filesystem::path d;
    ~Cleanup() {
      std::error_code e;
      std::filesystem::remove_all(d, e);
    }
  } cleanup{dir};
  std::vector<std::string> files;
  // An export reads every tile: all of them resident while it is written (beyond the memory
  // budget for that time).
  auto pin = registry_->PinResident(*entry, [](const SemanticMap& m) { return m.Tiles(); });
  if (!pin.ok()) return ToGrpcStatus(pin.status());
  {
    std::shared_lock lock((*entry)->map_mu);
    const SemanticMap& map = *(*entry)->map;
    const std::string base = (dir / req->map()).string();
    if (req->format() == v1::EXPORT_FORMAT_SMAP) {
      Status s = SaveMap(map, base + ".smap");
      if (!s.ok()) return ToGrpcStatus(s);
      files.push_back(base + ".smap");
    } else {
      ExportFormat f;
      switch (req->format()) {
        case v1::EXPORT_FORMAT_BT:
          f = ExportFormat::kBt;
          break;
        case v1::EXPORT_FORMAT_COLOR_OT:
          f = ExportFormat::kColorOt;
          break;
        case v1::EXPORT_FORMAT_PLY:
          f = ExportFormat::kPly;
          break;
        case v1::EXPORT_FORMAT_PCD:
          f = ExportFormat::kPcd;
          break;
        default:
          return Invalid("format must be one of BT, COLOR_OT, PLY, PCD, SMAP");
      }
      static const char* kExt[] = {".bt", ".ot", ".ply", ".pcd"};
      ExportOptions eo;
      eo.depth = DepthOf(req->depth());
      auto r = semmap::ExportMap(map, f, base + kExt[static_cast<int>(f)], eo);
      if (!r.ok()) return ToGrpcStatus(r.status());
      files = r->files;
      if (!r->sidecar.empty()) files.push_back(r->sidecar);
    }
  }
  constexpr size_t kChunk = 1 << 20;
  std::string buf(kChunk, '\0');
  for (const std::string& path : files) {
    std::ifstream in(path, std::ios::binary);
    if (!in) return grpc::Status(grpc::StatusCode::INTERNAL, "cannot read the exported file");
    uint64_t offset = 0;
    while (true) {
      if (ctx->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
      in.read(buf.data(), kChunk);
      const std::streamsize got = in.gcount();
      v1::ExportChunk c;
      c.set_file_name(std::filesystem::path(path).filename().string());
      c.set_offset(offset);
      c.set_data(buf.data(), static_cast<size_t>(got));
      c.set_last_of_file(!in);
      offset += static_cast<uint64_t>(got);
      if (!writer->Write(c)) return grpc::Status(grpc::StatusCode::CANCELLED, "client went away");
      if (!in) break;
    }
  }
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::WatchMap(grpc::ServerContext* ctx, const v1::WatchMapRequest* req,
                                      grpc::ServerWriter<v1::MapEvent>* writer) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kWatchMap, req->map()); !denied.ok()) return denied;
  auto entry = registry_->Get(req->map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  MapEntry& e = **entry;
  uint64_t next = req->after_seq() + 1;
  auto lost = [&e](uint64_t seq) {
    return std::binary_search(e.lost_scans.begin(), e.lost_scans.end(), LostScan{seq, ""},
                              [](const LostScan& a, const LostScan& b) { return a.seq < b.seq; });
  };
  while (!ctx->IsCancelled() && !shutting_down_) {
    // The in-memory feed holds the events of the last kMaxRecentChanges scans integrated since
    // the server started. Older events (after a restart, for an old after_seq, or for a client
    // that fell behind) come from the journal, which keeps every scan's state, but not the
    // tiles it changed.
    uint64_t from_memory = 0, integrated = 0;
    {
      std::lock_guard<std::mutex> st(e.state_mu);
      from_memory = e.recent_changes.empty() ? e.integrated_seq + 1 : e.recent_changes.front().seq;
      integrated = e.integrated_seq;
    }
    if (next < from_memory && next <= integrated) {
      const uint64_t first = next;
      const uint64_t end = std::min(from_memory, integrated + 1);
      for (; next < end; ++next) {
        if (ctx->IsCancelled() || shutting_down_) return grpc::Status::OK;
        if (lost(next)) continue;  // never integrated: no event (MapInfo.lost_seqs names it)
        auto state = registry_->ScanStateOf(*entry, next);
        if (state.status().code() == StatusCode::kNotFound) {
          // Only where the journal holds nothing any more: no store removes states today.
          return grpc::Status(grpc::StatusCode::OUT_OF_RANGE,
                              "after_seq " + std::to_string(req->after_seq()) + ": map '" + e.name +
                                  "' no longer holds the state of scan " + std::to_string(next) +
                                  "; the oldest event available is for sequence number " +
                                  std::to_string(from_memory) +
                                  "; read the map again (ExportMap, QueryRegion) and watch from "
                                  "its integrated_seq");
        }
        if (!state.ok()) return ToGrpcStatus(state.status());
        if (state->status == ScanStatus::kQueued) break;  // not decided yet: wait for it
        v1::MapEvent ev;
        ev.set_seq(next);
        ev.set_state(state->status == ScanStatus::kIntegrated ? v1::ScanStatus::STATE_INTEGRATED
                                                              : v1::ScanStatus::STATE_FAILED);
        ev.set_tiles_unknown(true);
        if (!writer->Write(ev)) return grpc::Status::OK;
      }
      if (next > first) continue;
      // Nothing to send yet (a state not written yet): wait as the in-memory feed does.
    }
    std::vector<MapEntry::Change> out;
    {
      std::unique_lock<std::mutex> s(e.state_mu);
      e.changed.wait_for(s, std::chrono::milliseconds(200),
                         [&] { return e.integrated_seq >= next || e.deleted; });
      if (e.deleted) return grpc::Status(grpc::StatusCode::NOT_FOUND, "the map was deleted");
      // The window moved past `next` while this client was away: the journal fills the gap
      // first (above), so that no event is skipped.
      if (!e.recent_changes.empty() && e.recent_changes.front().seq > next &&
          next <= e.integrated_seq) {
        continue;
      }
      for (const auto& c : e.recent_changes) {
        if (c.seq >= next) out.push_back(c);
      }
    }
    for (const auto& c : out) {
      v1::MapEvent ev;
      ev.set_seq(c.seq);
      ev.set_state(c.state.status == ScanStatus::kIntegrated ? v1::ScanStatus::STATE_INTEGRATED
                                                             : v1::ScanStatus::STATE_FAILED);
      for (const TileKey& t : c.tiles) {
        ev.add_changed_tiles(t.x);
        ev.add_changed_tiles(t.y);
        ev.add_changed_tiles(t.z);
      }
      if (!writer->Write(ev)) return grpc::Status::OK;
      next = c.seq + 1;
    }
  }
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::ExtractTraversable(grpc::ServerContext* ctx,
                                                const v1::ExtractTraversableRequest* req,
                                                grpc::ServerWriter<v1::TraversablePage>* writer) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kExtractTraversable, req->map()); !denied.ok()) {
    return denied;
  }
  return ExtractTraversableOn(*req, {ctx, [ctx] { return ctx->IsCancelled(); }},
                              [writer](const v1::TraversablePage& p) { return writer->Write(p); });
}

grpc::Status MapServiceImpl::ExtractTraversableOn(
    const v1::ExtractTraversableRequest& req, const CallContext& call,
    const std::function<bool(const v1::TraversablePage&)>& write) {
  const CallScope scope(this);
  if (shutting_down_) return Refuse();
  const SlotHold slot(&traversable_slots_);
  if (!slot.held()) {
    return Refused(
        call.grpc,
        NoFreeSlot("ExtractTraversable", traversable_slots_, "--max-concurrent-traversable"), true);
  }
  return ServeExtractTraversable(
      registry_, limits_.max_region_page,
      [this, &call] { return call.cancelled() || shutting_down_.load(); }, req, write);
}

grpc::Status MapServiceImpl::PlanPath(grpc::ServerContext* ctx, const v1::PlanPathRequest* req,
                                      v1::PlanPathResponse* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kPlanPath, req->map()); !denied.ok()) return denied;
  return PlanPathOn(*req, {ctx, [ctx] { return ctx->IsCancelled(); }}, resp);
}

grpc::Status MapServiceImpl::PlanPathOn(const v1::PlanPathRequest& req, const CallContext& call,
                                        v1::PlanPathResponse* resp) {
  const CallScope scope(this);
  if (shutting_down_) return Refuse();
  const SlotHold slot(&plan_slots_);
  if (!slot.held()) {
    return Refused(call.grpc, NoFreeSlot("PlanPath", plan_slots_, "--max-concurrent-plan"), true);
  }
  auto entry = registry_->Get(req.map());
  if (!entry.ok()) return ToGrpcStatus(entry.status().WithContext("map"));
  // The tiles the planner reads resident (PlanOnMap refuses a request that does not convert).
  TilePin pin;
  if (auto plan = convert::PlanRequestFromProto(req); plan.ok()) {
    Eigen::AlignedBox3d box;
    if (plan->bounds_m) {
      box = *plan->bounds_m;
    } else {
      box.extend(plan->start_m);
      box.extend(plan->goal_m);
      box.min().array() -= plan->margin_m;
      box.max().array() += plan->margin_m;
    }
    const double grow = plan->robot_height_m + plan->robot_radius_m + 1.0;
    auto pinned = registry_->PinResident(*entry, [&](const SemanticMap& m) {
      return TilesToReadForSurface(m, box.min(), box.max(), grow);
    });
    if (!pinned.ok()) return ToGrpcStatus(pinned.status());
    pin = std::move(*pinned);
  }
  return PlanOnMap(
      **entry, req, [this, &call] { return call.cancelled() || shutting_down_.load(); }, resp);
}

void MapServiceImpl::FillModelInfo(const ModelSummary& m, v1::ModelInfo* out) const {
  out->set_name(m.name);
  out->set_backend(m.backend);
  out->set_graph(m.graph);
  SchemaToProto(m.schema, out->mutable_schema());
  out->set_size_bytes(m.size_bytes);
  out->set_created_unix_s(static_cast<double>(m.created_unix_ms) / 1000.0);
  for (const std::string& map : registry_->MapsUsingModel(m.name)) out->add_used_by_maps(map);
}

grpc::Status MapServiceImpl::UploadModel(grpc::ServerContext* ctx,
                                         grpc::ServerReader<v1::UploadModelChunk>* reader,
                                         v1::ModelInfo* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kUploadModel, ""); !denied.ok()) return denied;
  const SlotHold slot(&upload_slots_);
  if (!slot.held())
    return Refused(ctx, NoFreeSlot("UploadModel", upload_slots_, "--max-concurrent-upload"), true);
  ModelSummary stored;
  grpc::Status s =
      ReceiveModel(registry_->models(), limits_.classify, Admission(), ctx, reader, &stored);
  if (!s.ok()) return s;
  FillModelInfo(stored, resp);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::ListModels(grpc::ServerContext* ctx, const v1::ListModelsRequest*,
                                        v1::ListModelsResponse* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  Caller caller = Caller::Unrestricted();
  if (auto denied = Authorize(ctx, Rpc::kListModels, "", &caller); !denied.ok()) return denied;
  auto models = registry_->models()->List();
  if (!models.ok()) return ToGrpcStatus(models.status());
  for (const ModelSummary& m : *models) FillModelInfo(m, resp->add_models());
  for (v1::ModelInfo& m : *resp->mutable_models()) HideUnreadable(caller, &m);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::GetModel(grpc::ServerContext* ctx, const v1::GetModelRequest* req,
                                      v1::ModelInfo* resp) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  Caller caller = Caller::Unrestricted();
  if (auto denied = Authorize(ctx, Rpc::kGetModel, req->name(), &caller); !denied.ok()) {
    return denied;
  }
  auto m = registry_->models()->Info(req->name());
  if (!m.ok()) return ToGrpcStatus(m.status());
  FillModelInfo(*m, resp);
  HideUnreadable(caller, resp);
  return grpc::Status::OK;
}

grpc::Status MapServiceImpl::DeleteModel(grpc::ServerContext* ctx,
                                         const v1::DeleteModelRequest* req,
                                         v1::DeleteModelResponse*) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kDeleteModel, req->name()); !denied.ok()) return denied;
  Status s = registry_->DeleteModel(req->name());
  if (s.ok()) spdlog::info("deleted model '{}'", req->name());
  return ToGrpcStatus(s);
}

grpc::Status MapServiceImpl::ClassifyScan(
    grpc::ServerContext* ctx,
    grpc::ServerReaderWriter<v1::ClassifyScanPage, v1::ClassifyScanChunk>* stream) {
  const CallScope scope(this, ctx);
  if (shutting_down_) return Refuse();
  if (auto denied = Authorize(ctx, Rpc::kClassifyScan, ""); !denied.ok()) return denied;
  return ServeClassifyScan(registry_->models(), limits_.classify, &classify_slots_, Admission(),
                           ctx, stream);
}

}  // namespace semmap::server
