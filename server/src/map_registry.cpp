#include "map_registry.h"

#include <malloc.h>
#include <pthread.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <utility>

#include "labeling.h"
#include "thread_priority.h"

namespace semmap::server {
namespace {

// The bytes a Scan holds (what a queued one costs in memory).
uint64_t ScanMemoryBytes(const Scan& s) {
  return s.points.size() * sizeof(Eigen::Vector3d) + s.raw_labels.size() * sizeof(int32_t) +
         s.labels.size() * sizeof(uint16_t) + s.label_probs.size() * sizeof(float) +
         s.intensity.size() * sizeof(float) + s.rgb.size();
}

double SecondsSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

// Installs tiles another replica committed (FollowStore): resident ones are replaced, evicted
// ones refresh their summary and stay evicted.
Status ReloadChangedTiles(SemanticMap* map, const std::vector<StoredTile>& tiles);

namespace {

// `seq`, or the last of the lost scans right after it: a lost scan is never integrated, so
// "integrated up to" passes over it (else a map that lost its newest scans would never count as
// caught up).
uint64_t PastLostScans(const MapEntry& e, uint64_t seq) {
  auto it = std::lower_bound(e.lost_scans.begin(), e.lost_scans.end(), seq + 1,
                             [](const LostScan& l, uint64_t s) { return l.seq < s; });
  while (it != e.lost_scans.end() && it->seq == seq + 1) {
    ++seq;
    ++it;
  }
  return seq;
}

}  // namespace

StatusOr<std::unique_ptr<MapRegistry>> MapRegistry::Open(MapStore* store, ModelStore* models,
                                                         const RegistryOptions& o) {
  std::unique_ptr<MapRegistry> r(new MapRegistry(store, models, o));
  r->replicated_ = store->capabilities().shared;
  if (r->replicated_ && r->options_.replica_id.empty()) {
    return Status::InvalidArgument("a shared store needs a replica id");
  }
  SEMMAP_ASSIGN_OR_RETURN(auto infos, store->ListMaps());
  SEMMAP_ASSIGN_OR_RETURN(auto bindings, models->Bindings());
  for (const StoredMapInfo& info : infos) {
    auto entry = std::make_shared<MapEntry>();
    r->AttachCaches(entry.get());
    entry->name = info.name;
    entry->options = info.options;
    entry->created_unix_ms = info.created_unix_ms;
    entry->generation = info.generation;
    entry->lost_scans = info.lost_scans;
    entry->loss_reason = info.loss_reason;
    entry->failed = info.scans_failed;
    if (auto b = bindings.find(info.name); b != bindings.end()) {
      entry->model = b->second;
      bindings.erase(b);
    }
    if (!info.lost_scans.empty()) {
      std::string seqs;
      for (const LostScan& l : info.lost_scans) {
        seqs += (seqs.empty() ? "" : ", ") + std::to_string(l.seq) +
                (l.client_scan_id.empty() ? "" : " ('" + l.client_scan_id + "')");
      }
      spdlog::error(
          "DATA_LOSS: map '{}': {} acknowledged scan(s) are lost: sequence number(s) {}: "
          "{}",
          info.name, info.lost_scans.size(), seqs, info.loss_reason);
    }
    // One map at a time: a map whose records do not read is served as unavailable, and the
    // others are served.
    Status loaded = info.damage;
    size_t num_tiles = 0, lazy_tiles = 0;
    if (loaded.ok()) loaded = r->LoadEntry(info, entry.get(), &num_tiles, &lazy_tiles);
    if (!loaded.ok()) {
      entry->map.reset();
      entry->queue.clear();
      entry->unavailable =
          loaded.code() == StatusCode::kIoError
              ? loaded.WithContext("map '" + info.name + "' is unavailable")
              : Status::DataLoss("map '" + info.name + "' is unavailable: " + loaded.message());
      spdlog::error("{} (the other maps are served; DeleteMap removes it)",
                    entry->unavailable.message());
      r->maps_[info.name] = entry;
      continue;
    }
    spdlog::info(
        "map '{}': {} tile(s), {} of them left in the store until first use; {} scan(s) "
        "to replay",
        info.name, num_tiles, lazy_tiles, entry->queue.size());
    // At start too: a policy that got stricter applies without waiting for new scans.
    r->ApplyRetention(*entry);
    r->queued_ += static_cast<int>(entry->queue.size());
    if (!entry->queue.empty()) r->ready_.push_back(entry);
    r->maps_[info.name] = entry;
  }
  // Bindings of maps that do not exist: a crash between writing a binding and creating its map,
  // or between deleting a map and its binding.
  for (const auto& [map, model] : bindings) {
    Status s = models->Unbind(map);
    if (!s.ok())
      spdlog::warn("cannot remove the stale model binding of '{}': {}", map, s.ToString());
  }
  r->EnforceBudget(nullptr);  // the tiles read at start (those without a summary) count
  if (r->replicated_) {
    // One thread claims, fuses and follows every map: integration of one map is serial anyway,
    // and on a shared store the maps' work spreads over the replicas instead.
    spdlog::info("replica '{}' on a shared store: integration lease {} s", r->options_.replica_id,
                 r->options_.replica_lease_s);
    r->workers_.emplace_back([raw = r.get()] {
      raw->LowerIngestPriority("semmap-ingest");
      raw->ReplicaLoop();
    });
    return r;
  }
  for (int i = 0; i < std::max(1, o.workers); ++i) {
    r->workers_.emplace_back([raw = r.get()] {
      raw->LowerIngestPriority("semmap-ingest");
      raw->WorkerLoop();
    });
  }
  for (int i = 0; i < o.classify_workers; ++i) {
    r->classifiers_.emplace_back([raw = r.get()] {
      raw->LowerIngestPriority("semmap-classify");
      raw->ClassifyLoop();
    });
  }
  if (o.traversable_refresh) r->refresher_ = std::thread([raw = r.get()] { raw->RefreshLoop(); });
  return r;
}

Status MapRegistry::LoadEntry(const StoredMapInfo& info, MapEntry* entry, size_t* num_tiles,
                              size_t* lazy_tiles) {
  SEMMAP_ASSIGN_OR_RETURN(entry->map, SemanticMap::Create(info.options));
  *lazy_tiles = 0;
  if (replicated_) {
    // The tiles and the progress they contain from one snapshot; the queued scans are claimed
    // by whichever replica holds the map's lease, so none are queued here.
    SEMMAP_ASSIGN_OR_RETURN(TileChanges all, store_->TilesChangedSince(info.name, 0));
    for (const StoredTile& t : all.tiles) {
      SEMMAP_RETURN_IF_ERROR(
          entry->map->SetTileData(t.key, t.data)
              .WithContext("tile record t/" + info.name + "/" + TileKeyName(t.key)));
    }
    *num_tiles = all.tiles.size();
    entry->acked_seq = all.last_seq;
    entry->integrated_seq = all.integrated_through;
    entry->map_seq = all.integrated_through;
    entry->failed = all.scans_failed;
    entry->store_tiles_version = all.tiles_version;
    return Status::Ok();
  }
  // Every tile the index has a summary for is installed evicted, without reading its data:
  // the start costs the index, not the map (docs/server.md, "Restart"). PinResident reads each
  // when a read or a scan first reaches below its cube root. Tiles without a summary (written
  // before the store kept one) are read now, as before.
  SEMMAP_ASSIGN_OR_RETURN(std::vector<TileIndexEntry> index, store_->LoadTileIndex(info.name));
  for (const TileIndexEntry& t : index) {
    if (!t.summary.empty()) {
      Status s = entry->map->InstallEvicted(t.key, t.summary);
      if (s.ok()) {
        // The record is still read once and its checksum checked (neither decoded nor kept),
        // so that a damaged tile makes its map unavailable now, as docs/reliability.md
        // promises, rather than failing the first call or scan that needs it.
        SEMMAP_RETURN_IF_ERROR(store_->GetTile(info.name, t.key)
                                   .status()
                                   .WithContext("checking the tile records t/" + info.name + "/ (" +
                                                TileKeyName(t.key) + ")"));
        ++*lazy_tiles;
        continue;
      }
      // The tile's data decides; a summary that does not decode costs only this read.
      spdlog::warn("map '{}': tile index record x/{}/{} does not decode ({}): the tile is read",
                   info.name, info.name, TileKeyName(t.key), s.ToString());
    }
    SEMMAP_ASSIGN_OR_RETURN(StoredTile tile, store_->GetTile(info.name, t.key));
    SEMMAP_RETURN_IF_ERROR(
        entry->map->SetTileData(tile.key, tile.data)
            .WithContext("tile record t/" + info.name + "/" + TileKeyName(tile.key)));
  }
  *num_tiles = index.size();
  entry->lazy_tiles = *lazy_tiles;
  SEMMAP_ASSIGN_OR_RETURN(auto pending, store_->PendingScans(info.name));
  entry->acked_seq = info.last_seq;
  // Everything up to the first pending scan is in the tiles (integrated or failed).
  entry->integrated_seq = pending.empty() ? info.last_seq : pending.front() - 1;
  entry->map_seq = entry->integrated_seq;
  for (uint64_t seq : pending) entry->queue.push_back({seq, nullptr});
  return Status::Ok();
}

MapRegistry::~MapRegistry() { Stop(); }

StatusOr<std::shared_ptr<MapEntry>> MapRegistry::CreateMap(const std::string& name,
                                                           const MapOptions& o,
                                                           const std::string& model) {
  SEMMAP_ASSIGN_OR_RETURN(auto map, SemanticMap::Create(o));
  if (!model.empty()) {
    // Loaded (and cached) outside the registry lock: parsing a large model takes a while.
    auto loaded = models_->Load(model);
    if (!loaded.ok()) return loaded.status().WithContext("config.model");
    Status same = classifier::CheckSameClasses((*loaded)->schema(), o.schema);
    if (!same.ok()) {
      return same.WithContext("config.model '" + model + "' and config.label_schema '" +
                              o.schema.name() + "'");
    }
  }
  std::lock_guard<std::mutex> lock(mu_);
  if (maps_.count(name)) return Status::AlreadyExists("map '" + name + "' already exists");
  if (deleting_.count(name)) {
    return Status::AlreadyExists("map '" + name +
                                 "' is being deleted: create it again once DeleteMap returns");
  }
  // The binding first: a crash before the map is created leaves a stale binding (removed at the
  // next start), never a map that lost its model. DeleteModel holds mu_ too, so the model cannot
  // go away between this check and the binding.
  if (!model.empty()) {
    SEMMAP_RETURN_IF_ERROR(models_->Info(model).status().WithContext("config.model"));
  }
  SEMMAP_RETURN_IF_ERROR(model.empty() ? models_->Unbind(name) : models_->Bind(name, model));
  auto created = store_->CreateMap(name, o);
  if (!created.ok()) {
    if (!model.empty()) (void)models_->Unbind(name);
    return created.status();
  }
  const StoredMapInfo& info = *created;
  auto entry = std::make_shared<MapEntry>();
  AttachCaches(entry.get());
  entry->name = name;
  entry->options = o;
  entry->model = model;
  entry->created_unix_ms = info.created_unix_ms;
  entry->generation = info.generation;
  entry->map = std::move(map);
  maps_[name] = entry;
  return entry;
}

Status MapRegistry::DeleteMap(const std::string& name) {
  std::shared_ptr<MapEntry> entry;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = maps_.find(name);
    if (it == maps_.end()) return Status::NotFound("no map '" + name + "'");
    entry = it->second;
    maps_.erase(it);
    deleting_.insert(name);
  }
  struct Deleted {  // every return below ends the deletion
    MapRegistry* r;
    const std::string& name;
    ~Deleted() {
      std::lock_guard<std::mutex> lock(r->mu_);
      r->deleting_.erase(name);
    }
  } deleted{this, name};
  {
    // Wait for a worker that holds the map; after `deleted` no worker takes it again.
    std::unique_lock<std::mutex> state(entry->state_mu);
    entry->deleted = true;
    entry->changed.wait(state, [&] { return !entry->busy; });
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::lock_guard<std::mutex> state(entry->state_mu);
    queued_ -= static_cast<int>(entry->queue.size());
    for (const MapEntry::Pending& p : entry->queue) queued_bytes_ -= p.bytes;
    entry->queue.clear();
    // Labelled ahead and never to be fused; a slot still being labelled is released by its
    // classify worker when it sees the map deleted.
    for (auto it = entry->labelled_ahead.begin(); it != entry->labelled_ahead.end();) {
      const uint64_t seq = it->first;
      const bool done = it->second->done;
      ++it;
      if (done) ReleaseLabelled(*entry, seq);
    }
    idle_cv_.notify_all();
  }
  classify_cv_.notify_all();
  entry->changed.notify_all();
  SEMMAP_RETURN_IF_ERROR(store_->DeleteMap(name));
  if (options_.after_store_delete_for_testing) options_.after_store_delete_for_testing(name);
  if (!entry->model.empty()) {
    // A failure leaves a stale binding, removed at the next start.
    Status s = models_->Unbind(name);
    if (!s.ok()) spdlog::warn("map '{}': cannot remove its model binding: {}", name, s.ToString());
  }
  return Status::Ok();
}

Status MapRegistry::DeleteModel(const std::string& name) {
  std::lock_guard<std::mutex> lock(mu_);
  // The stored bindings, not only the maps in memory: a map being deleted keeps its binding
  // until its own deletion is durable.
  SEMMAP_ASSIGN_OR_RETURN(auto bindings, models_->Bindings());
  std::string users;
  for (const auto& [map, model] : bindings) {
    if (model == name) users += (users.empty() ? "'" : ", '") + map + "'";
  }
  if (!users.empty()) {
    return Status::FailedPrecondition("model '" + name + "' is in use by map(s) " + users +
                                      "; delete those maps first");
  }
  return models_->Delete(name);
}

std::vector<std::string> MapRegistry::MapsUsingModel(const std::string& model) const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::string> out;
  for (const auto& [name, e] : maps_) {
    if (e->model == model) out.push_back(name);
  }
  return out;
}

StatusOr<std::shared_ptr<MapEntry>> MapRegistry::Get(const std::string& name) {
  SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapEntry> entry, GetAny(name));
  if (!entry->unavailable.ok()) return entry->unavailable;
  return entry;
}

StatusOr<std::shared_ptr<MapEntry>> MapRegistry::GetAny(const std::string& name) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = maps_.find(name);
    if (it != maps_.end()) return it->second;
  }
  if (replicated_ && ValidateMapName(name).ok()) {
    // Created by another replica since this one started.
    SEMMAP_ASSIGN_OR_RETURN(std::shared_ptr<MapEntry> found, Discover(name));
    if (found) return found;
  }
  return Status::NotFound("no map '" + name + "'");
}

StatusOr<std::shared_ptr<MapEntry>> MapRegistry::Discover(const std::string& name) {
  auto info = store_->GetMap(name);
  if (!info.ok() && info.status().code() == StatusCode::kNotFound) {
    return std::shared_ptr<MapEntry>();
  }
  if (!info.ok()) return info.status();
  auto entry = std::make_shared<MapEntry>();
  AttachCaches(entry.get());
  entry->name = info->name;
  entry->options = info->options;
  entry->created_unix_ms = info->created_unix_ms;
  entry->generation = info->generation;
  SEMMAP_ASSIGN_OR_RETURN(auto bindings, models_->Bindings());
  if (auto b = bindings.find(name); b != bindings.end()) entry->model = b->second;
  size_t num_tiles = 0, lazy_tiles = 0;
  Status loaded = info->damage;
  if (loaded.ok()) loaded = LoadEntry(*info, entry.get(), &num_tiles, &lazy_tiles);
  if (!loaded.ok()) {
    entry->map.reset();
    entry->unavailable =
        loaded.code() == StatusCode::kIoError
            ? loaded.WithContext("map '" + name + "' is unavailable")
            : Status::DataLoss("map '" + name + "' is unavailable: " + loaded.message());
  }
  std::lock_guard<std::mutex> lock(mu_);
  if (stopping_ || deleting_.count(name)) return std::shared_ptr<MapEntry>();
  auto [it, inserted] = maps_.emplace(name, entry);
  if (inserted) {
    spdlog::info("map '{}' (created by another replica): {} tile(s) loaded, integrated through {}",
                 name, num_tiles, entry->integrated_seq);
  }
  return it->second;
}

void MapRegistry::Forget(const std::shared_ptr<MapEntry>& entry) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = maps_.find(entry->name);
    if (it != maps_.end() && it->second == entry) maps_.erase(it);
  }
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    entry->deleted = true;
  }
  entry->changed.notify_all();
  spdlog::info("map '{}' was deleted (by another replica)", entry->name);
}

std::vector<std::shared_ptr<MapEntry>> MapRegistry::List() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::shared_ptr<MapEntry>> out;
  for (const auto& [name, e] : maps_) out.push_back(e);
  return out;
}

Status MapRegistry::QueueFull() const {
  return Status::ResourceExhausted("the ingest queue is full (" + std::to_string(queued_) + " of " +
                                   std::to_string(options_.queue_capacity) +
                                   " scans waiting to be integrated, --queue-capacity); retry "
                                   "after about 500 ms");
}

Status MapRegistry::CheckQueueRoom() const {
  std::lock_guard<std::mutex> lock(mu_);
  if (stopping_) return Status::Cancelled("the server is shutting down");
  return queued_ >= options_.queue_capacity ? QueueFull() : Status::Ok();
}

int MapRegistry::queued() const {
  std::lock_guard<std::mutex> lock(mu_);
  return queued_;
}

StatusOr<AppendResult> MapRegistry::Ingest(const std::shared_ptr<MapEntry>& entry,
                                           const std::string& client_scan_id, Scan scan) {
  std::lock_guard<std::mutex> ingest(entry->ingest_mu);
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    if (entry->deleted) return Status::NotFound("map '" + entry->name + "' was deleted");
  }
  // A duplicate is acknowledged even when the queue is full: it costs nothing.
  SEMMAP_ASSIGN_OR_RETURN(auto existing, store_->FindScanId(entry->name, client_scan_id));
  if (existing) return AppendResult{*existing, true};
  if (replicated_) {
    // Journaled is all a replica does: the lease holder claims it from the journal (woken by
    // the append's notification), whichever replica that is.
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (stopping_) return Status::Cancelled("the server is shutting down");
    }
    StatusOr<AppendResult> r =
        store_->AppendScan(entry->name, client_scan_id, scan, entry->generation);
    if (r.ok() && !r->duplicate) {
      std::lock_guard<std::mutex> s(entry->state_mu);
      entry->acked_seq = std::max(entry->acked_seq, r->seq);
    }
    return r;
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_) return Status::Cancelled("the server is shutting down");
    if (queued_ >= options_.queue_capacity) return QueueFull();
    ++queued_;  // reserve the slot before the (slow, synced) journal write
  }
  auto shared = std::make_shared<const Scan>(std::move(scan));
  // The generation makes the journal write refuse a map deleted (and maybe created again under
  // its name) since this call found it.
  StatusOr<AppendResult> r =
      store_->AppendScan(entry->name, client_scan_id, *shared, entry->generation);
  std::lock_guard<std::mutex> lock(mu_);
  if (!r.ok() || r->duplicate) {
    --queued_;
    idle_cv_.notify_all();
    return r;
  }
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    if (entry->deleted) {
      --queued_;
      idle_cv_.notify_all();
      return Status::NotFound("map '" + entry->name + "' was deleted");
    }
    entry->acked_seq = r->seq;
    // Kept in memory while the queued scans' bytes allow; else read back from the journal.
    const uint64_t bytes = ScanMemoryBytes(*shared);
    if (queued_bytes_ + bytes <= options_.max_queued_scan_bytes) {
      queued_bytes_ += bytes;
      entry->queue.push_back({r->seq, shared, bytes});
    } else {
      entry->queue.push_back({r->seq, nullptr, 0});
    }
    if (!entry->busy && entry->queue.size() == 1) ready_.push_back(entry);
  }
  work_cv_.notify_one();
  if (!entry->model.empty()) classify_cv_.notify_one();
  return r;
}

StatusOr<ScanState> MapRegistry::ScanStateOf(const std::shared_ptr<MapEntry>& entry, uint64_t seq) {
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    auto it = entry->recent_states.find(seq);
    if (it != entry->recent_states.end()) return it->second;
  }
  SEMMAP_ASSIGN_OR_RETURN(ScanState state, store_->GetScanState(entry->name, seq));
  if (replicated_ && state.status != ScanStatus::kQueued) {
    // Another replica fused it; until this one's map reflects it, here it is still queued (so
    // that waiting for a scan on any replica means that replica's answers contain it).
    std::lock_guard<std::mutex> s(entry->state_mu);
    if (seq > entry->integrated_seq) return ScanState{};
  }
  return state;
}

namespace {

// Names the calling thread (shown in top -H and /proc/PID/task/TID/comm; threads it starts
// inherit the name) and adds `nice` to its nice value, with a warning when the kernel refuses.
void NameAndLowerThisThread(const char* name, int nice) {
  pthread_setname_np(pthread_self(), name);
  const Status s = LowerThisThreadsPriority(nice);
  if (!s.ok()) spdlog::warn("thread {} keeps its CPU priority: {}", name, s.ToString());
}

}  // namespace

void MapRegistry::LowerIngestPriority(const char* name) const {
  NameAndLowerThisThread(name, options_.ingest_nice);
}

void MapRegistry::WorkerLoop() {
  const auto interval = std::chrono::duration<double>(options_.checkpoint_interval_s);
  while (true) {
    std::shared_ptr<MapEntry> entry;
    MapEntry::Pending item;
    bool checkpoint_only = false;
    {
      std::unique_lock<std::mutex> lock(mu_);
      const bool work =
          work_cv_.wait_for(lock, interval, [&] { return stopping_ || !ready_.empty(); });
      if (stopping_) return;
      if (!work) {
        // Idle: checkpoint a map whose integrated scans have waited long enough.
        for (const auto& [name, e] : maps_) {
          std::lock_guard<std::mutex> s(e->state_mu);
          if (!e->busy && !e->deleted && !e->uncheckpointed.empty() &&
              std::chrono::steady_clock::now() - e->first_uncheckpointed >= interval) {
            e->busy = true;
            entry = e;
            checkpoint_only = true;
            break;
          }
        }
        if (!entry) continue;
      } else {
        entry = ready_.front();
        ready_.pop_front();
        std::lock_guard<std::mutex> s(entry->state_mu);
        if (entry->deleted || entry->queue.empty()) continue;
        item = entry->queue.front();
        entry->queue.pop_front();
        queued_bytes_ -= item.bytes;
        entry->busy = true;
      }
    }
    if (checkpoint_only) {
      Status s = Checkpoint(entry);
      if (!s.ok()) spdlog::error("map '{}': checkpoint failed: {}", entry->name, s.ToString());
    } else {
      IntegrateOne(entry, item);
    }
    ReleaseHeld(entry, /*scan_done=*/!checkpoint_only);
  }
}

void MapRegistry::ReleaseHeld(const std::shared_ptr<MapEntry>& entry, bool scan_done) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (scan_done) --queued_;
    std::lock_guard<std::mutex> s(entry->state_mu);
    entry->busy = false;
    // Scans queued while it was held found it busy and did not make it ready.
    if (!entry->deleted && !entry->queue.empty()) ready_.push_back(entry);
    work_cv_.notify_one();
    idle_cv_.notify_all();
  }
  entry->changed.notify_all();
}

StatusOr<std::shared_ptr<const Scan>> MapRegistry::PrepareScan(const MapEntry& entry,
                                                               const MapEntry::Pending& item,
                                                               bool* labelled_by_model) {
  std::shared_ptr<const Scan> scan = item.scan;
  if (!scan) {
    auto j = store_->GetScan(entry.name, item.seq);
    if (!j.ok()) return j.status().WithContext("journal entry unreadable");
    scan = std::make_shared<const Scan>(std::move(j->scan));
  }
  // Classification of a scan that came without labels, before the map is locked (queries go on
  // meanwhile). The journal holds the scan as sent; its labels are computed again on a replay,
  // from the same journaled points with the same (immutable) model, so they are the same.
  if (!entry.model.empty() && NeedsClassification(*scan)) {
    if (labelled_by_model != nullptr) *labelled_by_model = true;
    const auto t0 = std::chrono::steady_clock::now();
    auto labelled = LabelWithModel(models_, entry.model, *scan);
    if (labelled.ok() && options_.observer != nullptr) {
      options_.observer->OnClassified(SecondsSince(t0));
    }
    if (!labelled.ok()) {
      return labelled.status().WithContext("classification with model '" + entry.model + "'");
    }
    scan = std::make_shared<const Scan>(std::move(*labelled));
  }
  return scan;
}

void MapRegistry::ClassifyLoop() {
  while (true) {
    std::shared_ptr<MapEntry> entry;
    MapEntry::Pending item;
    std::shared_ptr<MapEntry::LabelledAhead> slot;
    {
      std::unique_lock<std::mutex> lock(mu_);
      classify_cv_.wait(lock, [&] { return stopping_ || TakeClassifyWork(&entry, &item, &slot); });
      if (stopping_) return;  // nothing taken: the predicate looked at stopping_ first
    }
    // Outside every lock, beside the integration of the map's earlier scans. The exception
    // barrier of IntegrateOne, here: the scan then fails with the reason when its turn comes.
    MapEntry::LabelledAhead result;
    const char* stage = "the classification";  // what a throw interrupted
    try {
      auto scan = PrepareScan(*entry, item, &result.by_model);
      if (scan.ok()) {
        result.scan = *std::move(scan);
      } else {
        result.status = scan.status();
      }
      if (result.scan) {
        stage = "the ray casting";
        // The ray casting too, most of an integration: it reads only the map's options, so it
        // needs the map object alive, not its lock, and runs while the worker applies the
        // map's earlier scans. The integration worker then only applies.
        std::shared_ptr<const SemanticMap> map;
        {
          std::lock_guard<std::mutex> s(entry->state_mu);
          map = entry->map;
        }
        if (map) {
          const auto t0 = std::chrono::steady_clock::now();
          result.prepared = map->Prepare(*result.scan);
          result.prepare_s = SecondsSince(t0);
          result.prepared_for = map;
          if (result.prepared->ok() && options_.after_prepare_for_testing) {
            options_.after_prepare_for_testing(*result.scan);
          }
        }
      }
    } catch (const std::exception& e) {
      result.status = Status::Internal(std::string(stage) + " failed: " + e.what());
    } catch (...) {
      result.status = Status::Internal(std::string(stage) + " failed with an unknown exception");
    }
    result.done = true;
    {
      std::lock_guard<std::mutex> lock(mu_);
      std::lock_guard<std::mutex> s(entry->state_mu);
      *slot = std::move(result);
      if (entry->deleted) ReleaseLabelled(*entry, item.seq);
    }
    entry->changed.notify_all();
  }
}

bool MapRegistry::TakeClassifyWork(std::shared_ptr<MapEntry>* entry, MapEntry::Pending* item,
                                   std::shared_ptr<MapEntry::LabelledAhead>* slot) {
  if (labelled_ahead_ >= options_.classify_ahead_scans) return false;
  // The maps in turn, starting after the one served last, so that one busy map does not keep
  // the others' scans waiting.
  auto start = maps_.upper_bound(classify_cursor_);
  for (size_t n = 0; n < maps_.size(); ++n, ++start) {
    if (start == maps_.end()) start = maps_.begin();
    const std::shared_ptr<MapEntry>& e = start->second;
    if (e->model.empty()) continue;
    std::lock_guard<std::mutex> s(e->state_mu);
    if (e->deleted) continue;
    for (const MapEntry::Pending& p : e->queue) {
      if (e->labelled_ahead.count(p.seq) != 0) continue;
      *slot = std::make_shared<MapEntry::LabelledAhead>();
      e->labelled_ahead.emplace(p.seq, *slot);
      ++labelled_ahead_;
      *entry = e;
      *item = p;
      classify_cursor_ = start->first;
      return true;
    }
  }
  return false;
}

void MapRegistry::ReleaseLabelled(MapEntry& entry, uint64_t seq) {
  if (entry.labelled_ahead.erase(seq) != 0) --labelled_ahead_;
}

std::shared_ptr<MapEntry::LabelledAhead> MapRegistry::TakeLabelledAhead(
    MapEntry& entry, const MapEntry::Pending& item) {
  std::shared_ptr<MapEntry::LabelledAhead> slot;
  {
    std::unique_lock<std::mutex> s(entry.state_mu);
    auto it = entry.labelled_ahead.find(item.seq);
    if (it == entry.labelled_ahead.end()) return nullptr;
    slot = it->second;
    entry.changed.wait(s, [&] { return slot->done; });
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::lock_guard<std::mutex> s(entry.state_mu);
    ReleaseLabelled(entry, item.seq);
  }
  classify_cv_.notify_one();  // room in the stage
  return slot;
}

namespace {

ScanState FailedState(std::string reason) {
  ScanState state;
  state.status = ScanStatus::kFailed;
  if (reason.empty()) reason = "unknown failure";
  if (reason.size() > kMaxScanStateReasonLength) reason.resize(kMaxScanStateReasonLength);
  state.reason = std::move(reason);
  return state;
}

}  // namespace

void MapRegistry::IntegrateOne(const std::shared_ptr<MapEntry>& entry, MapEntry::Pending item) {
  // The exception barrier: whatever a scan does (a classifier or the map throwing, bad_alloc),
  // the scan is marked FAILED, durably at once (so a restart never retries it), and the server
  // goes on. A failure inside the integration may have left the map half-updated: it is rebuilt
  // from the stored tiles and the scans integrated since.
  ScanState state;
  IntegrationStats stats;
  bool map_touched = false;
  bool labelled_by_model = false;
  TilePin pin;  // the prepared scan's tiles, resident until applied
  // The exclusive holds of the map's lock, reported once it is released (the observer is
  // called holding none of the registry's locks).
  std::vector<std::pair<double, bool>> holds;  // seconds, the scan's last
  try {
    StatusOr<std::shared_ptr<const Scan>> scan = Status::Internal("not labelled");
    StatusOr<PreparedScan> prepared = Status::Internal("not prepared");
    bool cast_ahead = false;
    double cast_ahead_s = 0;
    if (auto slot = TakeLabelledAhead(*entry, item)) {
      scan = slot->status.ok() ? StatusOr<std::shared_ptr<const Scan>>(slot->scan) : slot->status;
      labelled_by_model = slot->by_model;
      if (scan.ok() && slot->prepared.has_value()) {
        // Only this worker (which holds the map) replaces it, so what holds here holds at the
        // Apply below.
        std::shared_lock shared(entry->map_mu);
        if (slot->prepared_for.lock() == entry->map) {
          prepared = std::move(*slot->prepared);
          cast_ahead = true;
          cast_ahead_s = slot->prepare_s;
        } else {
          spdlog::info("map '{}': scan {} was cast for a map since rebuilt; casting it again",
                       entry->name, item.seq);
        }
      }
    } else {
      scan = PrepareScan(*entry, item, &labelled_by_model);
    }
    // Ray casting, most of an integration, reads only the scan and the map's options: it runs
    // in the classify stage or here under the shared lock, beside queries; only applying its
    // updates takes the map exclusively (docs/server.md, "Concurrency").
    const auto t0 = std::chrono::steady_clock::now();
    if (scan.ok() && !cast_ahead) {
      {
        std::shared_lock shared(entry->map_mu);
        prepared = entry->map->Prepare(**scan);
      }
      if (prepared.ok() && options_.after_prepare_for_testing) {
        options_.after_prepare_for_testing(**scan);
      }
    }
    if (scan.ok() && prepared.ok() && NeedsPins(*entry)) {
      const std::vector<TileKey>& touched = prepared->stats().tiles_touched;
      auto pinned = PinResident(
          entry, [&touched](const SemanticMap&) { return touched; }, entry.get());
      if (pinned.ok()) {
        pin = std::move(*pinned);
      } else {
        prepared = pinned.status();  // the scan fails; the map is unchanged
      }
    }
    std::unique_lock lock(entry->map_mu);
    // Declared after `lock`: ends the last hold just before the lock is released.
    struct HoldTimer {
      std::vector<std::pair<double, bool>>* holds;
      std::chrono::steady_clock::time_point since = std::chrono::steady_clock::now();
      void End(bool last) { holds->emplace_back(SecondsSince(since), last); }
      ~HoldTimer() {
        try {
          End(true);
        } catch (...) {  // bad_alloc while unwinding from one: the figure is lost, not the server
        }
      }
    } hold{&holds};
    if (!scan.ok()) {
      state = FailedState(scan.status().ToString());
    } else if (!prepared.ok()) {
      state = FailedState(prepared.status().ToString());  // refused before the map changed
    } else {
      map_touched = true;
      // Tile by tile in runs of blocks, giving the lock up between runs: point queries whose
      // tiles are all applied or all pending read meanwhile, everything else waits for the whole
      // scan (MapMutex; docs/server.md, "Concurrency").
      entry->applying_seq = PastLostScans(*entry, item.seq);
      struct EndScan {
        MapMutex& mu;
        ~EndScan() { mu.EndScan(); }  // the lock is held: Apply returns or throws holding it
      } end_scan{entry->map_mu};
      const auto& hook = options_.between_tiles_for_testing;
      auto r = entry->map->Apply(
          std::move(*prepared),
          [&] {
            hold.End(false);
            // The run's tile changed: the traversable blocks that depend on it go now, before a
            // reader of the state after it comes in (LockToReadColumns); a reader of the state
            // before it cannot come in until the scan is applied.
            const std::vector<TileKey> run_tile{entry->map->LastRunTile()};
            NoteMapChanged(*entry, &run_tile);
            entry->map_mu.YieldBetweenTiles([&] {
              if (hook) hook();
            });
            hold.since = std::chrono::steady_clock::now();
          },
          options_.apply_step_blocks);
      if (r.ok() && options_.observer != nullptr) {
        options_.observer->OnIntegrated(cast_ahead_s + SecondsSince(t0));  // casting, applying
      }
      if (r.ok() && options_.after_integrate_for_testing) {
        options_.after_integrate_for_testing(**scan);
      }
      if (r.ok()) {
        stats = std::move(*r);
        NoteMapChanged(*entry, &stats.tiles_touched);
        state.status = ScanStatus::kIntegrated;
        state.points_used = stats.points_used;
        // Points without a usable label still update occupancy: only non-finite ones are
        // dropped.
        state.points_dropped = stats.dropped_nonfinite;
        state.points_unlabelled = stats.dropped_unlabelled;
        state.points_unmapped_label = stats.unmapped_labels;
      } else {
        state = FailedState(r.status().ToString());  // refused before the map changed
        map_touched = false;
      }
    }
    entry->map_seq = PastLostScans(*entry, item.seq);
  } catch (const std::exception& e) {
    state = FailedState(std::string("the integration failed: ") + e.what());
    stats = IntegrationStats{};
  } catch (...) {
    state = FailedState("the integration failed with an unknown exception");
    stats = IntegrationStats{};
  }
  if (options_.observer != nullptr) {
    for (const auto& [seconds, last] : holds) options_.observer->OnExclusiveHold(seconds, last);
  }
  // Kept with the state: journal retention may remove the raw scan that tells it.
  state.labelled_by_model = labelled_by_model;
  const bool failed = state.status == ScanStatus::kFailed;
  if (failed) {
    spdlog::warn("map '{}': scan {} failed: {}", entry->name, item.seq, state.reason);
  }
  if (failed && map_touched) {
    std::unique_lock lock(entry->map_mu);
    Status rebuilt;
    try {
      NoteMapChanged(*entry, nullptr);
      rebuilt = RebuildMap(*entry);
    } catch (const std::exception& e) {
      rebuilt = Status::Internal(std::string("rebuilding threw: ") + e.what());
    }
    if (!rebuilt.ok()) {
      spdlog::error("map '{}': cannot rebuild the map after scan {} failed: {}", entry->name,
                    item.seq, rebuilt.ToString());
    } else {
      spdlog::info("map '{}': rebuilt without scan {}", entry->name, item.seq);
    }
    entry->map_seq = PastLostScans(*entry, item.seq);
  }
  bool checkpoint = failed;  // the FAILED mark is made durable at once
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    entry->integrated_seq = PastLostScans(*entry, item.seq);
    if (failed) ++entry->failed;
    for (const TileKey& t : stats.tiles_touched) entry->dirty_tiles.insert(t);
    if (entry->uncheckpointed.empty())
      entry->first_uncheckpointed = std::chrono::steady_clock::now();
    entry->uncheckpointed.push_back({item.seq, state});
    entry->recent_states[item.seq] = state;
    entry->recent_changes.push_back({item.seq, state, stats.tiles_touched});
    if (entry->recent_changes.size() > MapEntry::kMaxRecentChanges)
      entry->recent_changes.pop_front();
    const double age = std::chrono::duration<double>(std::chrono::steady_clock::now() -
                                                     entry->first_uncheckpointed)
                           .count();
    checkpoint =
        checkpoint ||
        static_cast<int>(entry->uncheckpointed.size()) >= options_.checkpoint_every_scans ||
        age >= options_.checkpoint_interval_s;
  }
  // A replica commits its claimed batch as a whole (ReplicaStep).
  if (checkpoint && !replicated_) {
    Status s = Checkpoint(entry);
    if (!s.ok()) spdlog::error("map '{}': checkpoint failed: {}", entry->name, s.ToString());
  }
  pin = TilePin();
  EnforceBudget(entry.get());
  if (map_touched && !failed && options_.traversable_refresh) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      refresh_wanted_ = true;
    }
    refresh_cv_.notify_one();
  }
}

void MapRegistry::RefreshLoop() {
  // Background work: below the RPC handlers and the ingest (at its default nice value).
  constexpr int kRefreshNice = 10;
  NameAndLowerThisThread("semmap-refresh", kRefreshNice);
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    refresh_cv_.wait(lock, [&] { return stopping_ || refresh_wanted_; });
    if (stopping_) return;
    refresh_wanted_ = false;
    std::vector<std::shared_ptr<MapEntry>> entries;
    for (const auto& [name, e] : maps_) entries.push_back(e);
    lock.unlock();
    for (const auto& entry : entries) {
      if (NeedsPins(*entry) || !entry->unavailable.ok()) continue;
      for (;;) {
        {
          std::lock_guard<std::mutex> s(mu_);
          if (stopping_) break;
        }
        if (!entry->traversable_cache->RefreshPending()) break;
        // One block per hold, whole scans only (lock_shared waits while a scan is partly
        // applied): a worker that wants the map waits for one block at most (writer first).
        std::shared_lock<MapMutex> shared(entry->map_mu);
        if (entry->map == nullptr) break;
        StatusOr<bool> r =
            entry->traversable_cache->Refresh(*entry->map, options_.traversable_refresh_recent_s);
        if (!r.ok() || !*r) break;
      }
    }
    lock.lock();
  }
}

Status MapRegistry::RebuildMap(MapEntry& entry) {
  SEMMAP_ASSIGN_OR_RETURN(auto map, SemanticMap::Create(entry.options));
  SEMMAP_ASSIGN_OR_RETURN(auto tiles, store_->LoadTiles(entry.name));
  for (const StoredTile& t : tiles) SEMMAP_RETURN_IF_ERROR(map->SetTileData(t.key, t.data));
  std::vector<uint64_t> redo;
  {
    std::lock_guard<std::mutex> s(entry.state_mu);
    for (const ScanStateUpdate& u : entry.uncheckpointed) {
      if (u.state.status == ScanStatus::kIntegrated) redo.push_back(u.seq);
    }
  }
  for (uint64_t seq : redo) {
    SEMMAP_ASSIGN_OR_RETURN(auto scan, PrepareScan(entry, MapEntry::Pending{seq, nullptr}));
    SEMMAP_RETURN_IF_ERROR(map->Integrate(*scan).status().WithContext(
        "scan " + std::to_string(seq) + " integrated again"));
  }
  std::shared_ptr<SemanticMap> old;  // freed below, not under state_mu
  {
    std::lock_guard<std::mutex> s(entry.state_mu);  // the classify stage reads it under either
    old = std::exchange(entry.map, std::move(map));
  }
  return Status::Ok();
}

Status MapRegistry::Checkpoint(const std::shared_ptr<MapEntry>& entry) {
  std::vector<ScanStateUpdate> updates;
  std::set<TileKey> dirty;
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    if (entry->deleted || entry->uncheckpointed.empty()) return Status::Ok();
    updates = entry->uncheckpointed;
    dirty = entry->dirty_tiles;
  }
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<TileWrite> tiles;
  {
    std::shared_lock lock(entry->map_mu);
    for (const TileKey& t : dirty) {
      auto data = entry->map->TileData(t);
      if (!data.ok()) return data.status();
      // The summary goes into the store's tile index with the tile, so that the next start
      // installs it evicted without reading it (LoadEntry).
      auto summary = entry->map->TileSummary(t);
      if (!summary.ok()) return summary.status();
      tiles.push_back({t, std::move(*data), std::move(*summary)});
    }
  }
  if (replicated_) {
    // Onto the base this replica fused on: refused (FAILED_PRECONDITION) when another replica
    // committed meanwhile, so no scan is fused twice even when the lease ran out mid-batch.
    uint64_t base = 0;
    {
      std::lock_guard<std::mutex> s(entry->state_mu);
      base = entry->store_tiles_version;
    }
    SEMMAP_RETURN_IF_ERROR(
        store_->CommitClaimedTiles(entry->name, options_.replica_id, base, tiles, updates));
    std::lock_guard<std::mutex> s(entry->state_mu);
    entry->store_tiles_version = base + 1;
  } else {
    SEMMAP_RETURN_IF_ERROR(store_->CommitTiles(entry->name, tiles, updates));
  }
  if (options_.observer != nullptr) options_.observer->OnCheckpoint(SecondsSince(t0));
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    // Only what this checkpoint wrote is done. The caller holds the map (`busy`), so no scan
    // was integrated in between.
    entry->uncheckpointed.clear();
    entry->dirty_tiles.clear();
    for (const ScanStateUpdate& u : updates) entry->recent_states.erase(u.seq);
  }
  // The scans just checkpointed may now leave the journal.
  ApplyRetention(*entry);
  return Status::Ok();
}

void MapRegistry::ApplyRetention(const MapEntry& entry) {
  if (options_.journal_retention_bytes == 0 && options_.journal_retention_age_s <= 0) return;
  JournalRetention r;
  r.max_bytes = options_.journal_retention_bytes;
  r.max_age_ms = static_cast<int64_t>(options_.journal_retention_age_s * 1000.0);
  r.now_unix_ms = options_.retention_clock_for_testing ? options_.retention_clock_for_testing()
                                                       : StoreNowUnixMs();
  const auto t0 = std::chrono::steady_clock::now();
  auto pruned = store_->PruneJournal(entry.name, r);
  if (!pruned.ok()) {
    spdlog::warn(
        "map '{}': journal retention failed (the raw scans stay until the next "
        "checkpoint): {}",
        entry.name, pruned.status().ToString());
    return;
  }
  if (pruned->scans > 0) {
    spdlog::info(
        "map '{}': journal retention removed {} raw scan(s), {} bytes, through sequence number "
        "{} (their states and client scan ids are kept), in {:.3f} s",
        entry.name, pruned->scans, pruned->bytes, pruned->pruned_seq,
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  if (!pruned->held_back.empty()) {
    spdlog::debug("map '{}': journal retention: {}", entry.name, pruned->held_back);
  }
}

void MapRegistry::WaitIdle() {
  if (replicated_) {
    // Until this replica's maps reflect every scan journaled when the call began (by any
    // replica).
    for (const auto& e : List()) {
      if (!e->unavailable.ok()) continue;
      auto info = store_->GetMap(e->name);
      if (!info.ok()) continue;
      std::unique_lock<std::mutex> s(e->state_mu);
      while (e->integrated_seq < info->last_seq && !e->deleted && !replica_stop_) {
        e->changed.wait_for(s, std::chrono::milliseconds(100));
      }
    }
    return;
  }
  std::unique_lock<std::mutex> lock(mu_);
  idle_cv_.wait(lock, [&] { return queued_ == 0 || stopping_; });
}

void MapRegistry::ReplicaLoop() {
  const double poll_s = std::max(0.01, options_.replica_poll_s);
  const auto poll = std::chrono::duration<double>(poll_s);
  bool feed = store_->capabilities().change_feed;
  auto listed = std::chrono::steady_clock::now();
  while (!replica_stop_) {
    bool worked = false;
    for (const auto& e : List()) {
      if (replica_stop_) break;
      if (!e->unavailable.ok()) continue;
      worked = ReplicaStep(e) || worked;
    }
    if (replica_stop_) break;
    if (std::chrono::steady_clock::now() - listed >= poll) {
      // Maps created by other replicas, when the feed missed them.
      listed = std::chrono::steady_clock::now();
      auto maps = store_->ListMaps();
      if (maps.ok()) {
        for (const StoredMapInfo& m : *maps) {
          auto known = GetAny(m.name);
          if (known.ok() && (*known)->generation != m.generation) {
            Forget(*known);  // another map of the same name now
            (void)GetAny(m.name);
          }
        }
      }
    }
    if (worked) continue;
    if (feed) {
      auto changed = store_->WaitForChanges(poll_s);
      if (changed.ok()) {
        for (const std::string& name : *changed) {
          if (ValidateMapName(name).ok()) (void)GetAny(name);
        }
        continue;
      }
      if (changed.status().code() == StatusCode::kUnimplemented) feed = false;
      spdlog::debug("replica '{}': change feed: {}", options_.replica_id,
                    changed.status().ToString());
    }
    std::unique_lock<std::mutex> lock(mu_);
    work_cv_.wait_for(lock, poll, [&] { return replica_stop_.load(); });
  }
}

bool MapRegistry::ReplicaStep(const std::shared_ptr<MapEntry>& entry) {
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    if (entry->deleted || entry->busy) return false;
    entry->busy = true;  // DeleteMap waits for it
  }
  struct Release {
    MapEntry* e;
    ~Release() {
      {
        std::lock_guard<std::mutex> s(e->state_mu);
        e->busy = false;
      }
      e->changed.notify_all();
    }
  } release{entry.get()};
  const double lease_s = options_.replica_lease_s;
  const size_t batch = static_cast<size_t>(std::max(1, options_.checkpoint_every_scans));
  auto claim = store_->ClaimScans(entry->name, options_.replica_id, batch, lease_s);
  if (!claim.ok()) {
    if (claim.status().code() == StatusCode::kNotFound) {
      Forget(entry);
    } else {
      spdlog::warn("map '{}': claiming its scans failed: {}", entry->name,
                   claim.status().ToString());
    }
    return false;
  }
  if (claim->generation != entry->generation) {
    // Deleted and created again under its name by another replica: this entry is the old map.
    // The new one is loaded afresh (with its own options) on its next use or poll.
    if (claim->granted) (void)store_->ClaimScans(entry->name, options_.replica_id, 0, 0.0);
    Forget(entry);
    return false;
  }
  bool worked = false;
  uint64_t have = 0;
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    have = entry->store_tiles_version;
  }
  if (claim->tiles_version != have) {
    // Another replica committed: reload what it wrote, so that this map is the store's again
    // (also the base this replica fuses its claim onto).
    Status followed = FollowStore(entry, false);
    if (!followed.ok()) {
      spdlog::warn("map '{}': reloading the changed tiles failed ({}); reloading every tile",
                   entry->name, followed.ToString());
      followed = FollowStore(entry, true);
    }
    if (!followed.ok()) {
      spdlog::error("map '{}': cannot reload its tiles: {}", entry->name, followed.ToString());
      return false;
    }
    worked = true;
  }
  if (!claim->granted || claim->seqs.empty()) return worked;
  if (!claim->taken_over_from.empty()) {
    spdlog::warn(
        "map '{}': the integration lease of replica '{}' expired; replica '{}' takes its scans "
        "over from sequence number {}",
        entry->name, claim->taken_over_from, options_.replica_id, claim->seqs.front());
  }
  auto renewed = std::chrono::steady_clock::now();
  for (uint64_t seq : claim->seqs) {
    if (replica_stop_) break;  // the rest stays queued, claimed by no live lease after Stop
    {
      std::lock_guard<std::mutex> s(entry->state_mu);
      if (seq <= entry->integrated_seq) continue;
    }
    IntegrateOne(entry, MapEntry::Pending{seq, nullptr, 0});
    entry->changed.notify_all();
    if (SecondsSince(renewed) >= lease_s / 3) {
      renewed = std::chrono::steady_clock::now();
      auto renewal = store_->ClaimScans(entry->name, options_.replica_id, 0, lease_s);
      // Lost to another replica (this one stalled past its lease): its commit below decides
      // which of the two fused the scans; the loser reloads.
      if (renewal.ok() && !renewal->granted) break;
    }
  }
  Status committed = Checkpoint(entry);
  if (!committed.ok()) {
    if (committed.code() == StatusCode::kFailedPrecondition) {
      spdlog::info("map '{}': {}; reloading its tiles", entry->name, committed.message());
    } else {
      spdlog::error("map '{}': committing the claimed scans failed ({}); reloading its tiles",
                    entry->name, committed.ToString());
    }
    // What this replica fused is not in the store: the map is the store's again, and the scans
    // stay queued for the next claim (this replica's or another's).
    {
      std::lock_guard<std::mutex> s(entry->state_mu);
      entry->uncheckpointed.clear();
      entry->dirty_tiles.clear();
      entry->recent_states.clear();
    }
    Status followed = FollowStore(entry, true);
    if (!followed.ok()) {
      spdlog::error("map '{}': cannot reload its tiles: {}", entry->name, followed.ToString());
    }
  }
  return true;
}

Status MapRegistry::FollowStore(const std::shared_ptr<MapEntry>& entry, bool full) {
  uint64_t since = 0;
  if (!full) {
    std::lock_guard<std::mutex> s(entry->state_mu);
    since = entry->store_tiles_version;
  }
  SEMMAP_ASSIGN_OR_RETURN(TileChanges changes, store_->TilesChangedSince(entry->name, since));
  std::unique_ptr<SemanticMap> fresh;
  if (full) {
    // Built beside the served map, so that queries go on meanwhile.
    SEMMAP_ASSIGN_OR_RETURN(fresh, SemanticMap::Create(entry->options));
    for (const StoredTile& t : changes.tiles) {
      SEMMAP_RETURN_IF_ERROR(fresh->SetTileData(t.key, t.data));
    }
  }
  {
    std::unique_lock lock(entry->map_mu);
    if (full) {
      std::shared_ptr<SemanticMap> old;  // freed at the end of the block, not under state_mu
      {
        std::lock_guard<std::mutex> s(entry->state_mu);  // as RebuildMap
        old = std::exchange(entry->map, std::move(fresh));
      }
      NoteMapChanged(*entry, nullptr);
    } else {
      std::vector<TileKey> keys;
      for (const StoredTile& t : changes.tiles) keys.push_back(t.key);
      NoteMapChanged(*entry, &keys);
      // A failure here leaves the map partly updated: the caller reloads in full.
      SEMMAP_RETURN_IF_ERROR(ReloadChangedTiles(entry->map.get(), changes.tiles));
    }
    entry->map_seq = changes.integrated_through;
  }
  {
    std::lock_guard<std::mutex> s(entry->state_mu);
    entry->integrated_seq = changes.integrated_through;
    entry->acked_seq = std::max(entry->acked_seq, changes.last_seq);
    entry->failed = changes.scans_failed;
    entry->store_tiles_version = changes.tiles_version;
  }
  entry->changed.notify_all();
  return Status::Ok();
}

void MapRegistry::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && workers_.empty()) return;
    stopping_ = true;
    replica_stop_ = true;
  }
  work_cv_.notify_all();
  idle_cv_.notify_all();
  classify_cv_.notify_all();
  refresh_cv_.notify_all();
  if (refresher_.joinable()) refresher_.join();
  const bool joined = !workers_.empty();
  for (auto& t : workers_) t.join();
  workers_.clear();
  for (auto& t : classifiers_) t.join();
  classifiers_.clear();
  if (replicated_ && joined) {
    // Gives the leases back, so that another replica claims the maps' next scans at once
    // instead of after the lease.
    for (const auto& entry : List()) {
      auto released = store_->ClaimScans(entry->name, options_.replica_id, 0, 0.0);
      if (!released.ok() && released.status().code() != StatusCode::kNotFound) {
        spdlog::warn("map '{}': releasing the integration lease failed: {}", entry->name,
                     released.status().ToString());
      }
    }
  }
  for (const auto& entry : List()) {
    Status s = Checkpoint(entry);
    if (!s.ok()) spdlog::error("map '{}': final checkpoint failed: {}", entry->name, s.ToString());
  }
}

void MapRegistry::NoteMapChanged(MapEntry& entry, const std::vector<TileKey>* tiles) {
  if (tiles == nullptr) {
    entry.traversable_cache->Clear();
  } else {
    entry.traversable_cache->Invalidate(*tiles, entry.map->tile_depth());
  }
}

void MapRegistry::AttachCaches(MapEntry* entry) const {
  entry->surface_reads_wait_for_whole_scans = options_.surface_reads_wait_for_whole_scans;
  entry->traversable_cache =
      std::make_unique<planning::TraversableCache>(options_.traversable_cache);
}

}  // namespace semmap::server

namespace semmap::server {

// --- The memory budget ---------------------------------------------------------------------

std::vector<TileKey> TilesToReadInBox(const SemanticMap& map, const Eigen::Vector3d& min_m,
                                      const Eigen::Vector3d& max_m, int depth) {
  if (depth <= kTreeDepth - map.tile_depth()) return {};
  return map.TilesInBox(min_m, max_m);
}

std::vector<TileKey> TilesToReadForSurface(const SemanticMap& map, const Eigen::Vector3d& min_m,
                                           const Eigen::Vector3d& max_m, double grow_m) {
  const double g = grow_m + map.resolution() * static_cast<double>(int64_t{1} << map.tile_depth());
  constexpr double kEveryHeight = 1e12;  // TilesInBox clamps to the map's extent
  return map.TilesInBox(Eigen::Vector3d(min_m.x() - g, min_m.y() - g, -kEveryHeight),
                        Eigen::Vector3d(max_m.x() + g, max_m.y() + g, kEveryHeight));
}

std::shared_lock<MapMutex> LockToReadPoints(const MapEntry& e, const double* xyz, size_t n,
                                            int depth, uint64_t* seq) {
  ScanView view = ScanView::kBefore;
  e.map_mu.lock_shared_if([&] {
    view = e.map->ViewOfPoints(xyz, n, depth);
    return view != ScanView::kMixed;
  });
  *seq = view == ScanView::kAfter ? e.applying_seq : e.map_seq;
  return std::shared_lock<MapMutex>(e.map_mu, std::adopt_lock);
}

std::shared_lock<MapMutex> LockToReadBox(const MapEntry& e, const BoxQuery& q, uint64_t* seq) {
  ScanView view = ScanView::kBefore;
  e.map_mu.lock_shared_if([&] {
    view = e.map->ViewOfBoxByBlocks(q);
    return view != ScanView::kMixed;
  });
  *seq = view == ScanView::kAfter ? e.applying_seq : e.map_seq;
  return std::shared_lock<MapMutex>(e.map_mu, std::adopt_lock);
}

std::shared_lock<MapMutex> LockToReadColumns(
    const MapEntry& e,
    const std::function<StatusOr<Eigen::AlignedBox2d>(const SemanticMap&)>& columns,
    uint64_t* seq) {
  if (e.surface_reads_wait_for_whole_scans) {
    std::shared_lock<MapMutex> lock(e.map_mu);
    *seq = e.map_seq;
    return lock;
  }
  ScanView view = ScanView::kBefore;
  e.map_mu.lock_shared_if([&] {
    const SemanticMap& m = *e.map;
    StatusOr<Eigen::AlignedBox2d> c = columns(m);
    if (!c.ok()) return false;
    // Every height, within the extent ForEachVoxel accepts (a box it refuses would view as
    // kBefore without looking).
    const double lim = static_cast<double>(kMaxGlobalIndex - 2) * m.resolution();
    BoxQuery q;
    q.min_m = Eigen::Vector3d(std::max(c->min().x(), -lim), std::max(c->min().y(), -lim), -lim);
    q.max_m = Eigen::Vector3d(std::min(c->max().x(), lim), std::min(c->max().y(), lim), lim);
    if (!(q.min_m.array() <= q.max_m.array()).all()) return false;
    view = m.ViewOfBox(q);
    return view != ScanView::kMixed;
  });
  *seq = view == ScanView::kAfter ? e.applying_seq : e.map_seq;
  return std::shared_lock<MapMutex>(e.map_mu, std::adopt_lock);
}

std::vector<TileKey> TilesToReadAtPoints(const SemanticMap& map, const double* xyz, size_t n,
                                         int depth) {
  if (depth <= kTreeDepth - map.tile_depth()) return {};
  std::vector<Eigen::Vector3d> points(n);
  for (size_t i = 0; i < n; ++i)
    points[i] = Eigen::Vector3d(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
  return map.TilesOfPoints(points);
}

TilePin::TilePin(TilePin&& other) noexcept
    : entry_(std::move(other.entry_)),
      tiles_(std::move(other.tiles_)),
      enforce_(std::exchange(other.enforce_, nullptr)) {}

TilePin::TilePin(std::shared_ptr<MapEntry> entry, std::vector<TileKey> tiles)
    : entry_(std::move(entry)), tiles_(std::move(tiles)) {
  if (!entry_) return;
  std::lock_guard<std::mutex> s(entry_->state_mu);
  for (const TileKey& t : tiles_) ++entry_->pinned[t];
}

TilePin& TilePin::operator=(TilePin&& other) noexcept {
  if (this != &other) {
    Release();
    entry_ = std::move(other.entry_);
    tiles_ = std::move(other.tiles_);
    enforce_ = std::exchange(other.enforce_, nullptr);
  }
  return *this;
}

TilePin::~TilePin() { Release(); }

void TilePin::Release() {
  if (!entry_) return;
  {
    std::lock_guard<std::mutex> s(entry_->state_mu);
    for (const TileKey& t : tiles_) {
      auto it = entry_->pinned.find(t);
      if (it != entry_->pinned.end() && --it->second == 0) entry_->pinned.erase(it);
    }
  }
  entry_.reset();
  tiles_.clear();
  if (MapRegistry* r = std::exchange(enforce_, nullptr)) r->EnforceBudget(nullptr);
}

Status ReloadChangedTiles(SemanticMap* map, const std::vector<StoredTile>& tiles) {
  for (const StoredTile& t : tiles) {
    const bool resident = map->IsResident(t.key);
    SEMMAP_RETURN_IF_ERROR(map->SetTileData(t.key, t.data));
    // An evicted tile stays evicted: loaded only to refresh the summary above it, which the
    // nodes above tile level read, then dropped again (the store holds these bytes).
    if (!resident) SEMMAP_RETURN_IF_ERROR(map->Evict(t.key));
  }
  return Status::Ok();
}

StatusOr<TilePin> MapRegistry::PinResident(
    const std::shared_ptr<MapEntry>& entry,
    const std::function<std::vector<TileKey>(const SemanticMap&)>& tiles_of,
    const MapEntry* holding) {
  if (!NeedsPins(*entry)) return TilePin();
  // Tile keys and residency only, which a scan partly applied does not make inconsistent (it
  // adds resident tiles): taken between two tiles of a scan too, so that a point query's pin
  // does not wait for the whole scan.
  auto lock_any = [&entry] {
    entry->map_mu.lock_shared_if([] { return true; });
    return std::shared_lock<MapMutex>(entry->map_mu, std::adopt_lock);
  };
  std::vector<TileKey> tiles;
  {
    const auto lock = lock_any();
    tiles = tiles_of(*entry->map);
  }
  // Pinned before residency is checked: an eviction after this sees the pin and leaves them.
  TilePin pin(entry, tiles);
  std::vector<TileKey> missing;
  {
    const auto lock = lock_any();
    missing = entry->map->NonResident(tiles);
    entry->map->Touch(tiles);
  }
  if (missing.empty()) return pin;
  // Read without the map's lock (queries and the worker go on), installed under it.
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<StoredTile> read;
  read.reserve(missing.size());
  for (const TileKey& t : missing) {
    auto stored = store_->GetTile(entry->name, t);
    if (!stored.ok()) {
      return Status::DataLoss("map '" + entry->name + "': evicted tile " + TileKeyName(t) +
                              " does not read from the store: " + stored.status().message());
    }
    read.push_back(std::move(*stored));
  }
  size_t loaded = 0;
  {
    std::unique_lock lock(entry->map_mu);
    for (const StoredTile& t : read) {
      if (entry->map->IsResident(t.key)) continue;  // loaded by another reader meanwhile
      SEMMAP_RETURN_IF_ERROR(entry->map->Load(t.key, t.data)
                                 .WithContext("map '" + entry->name + "': tile record t/" +
                                              entry->name + "/" + TileKeyName(t.key)));
      ++loaded;
    }
  }
  if (loaded > 0) {
    entry->tile_loads += loaded;
    // Without a budget only tiles a start left evicted are ever missing; with one the count
    // only decides whether pins are needed, which the budget decides anyway.
    uint64_t lazy = entry->lazy_tiles.load();
    while (lazy > 0 && !entry->lazy_tiles.compare_exchange_weak(
                           lazy, lazy - std::min<uint64_t>(lazy, loaded))) {
    }
    if (options_.observer != nullptr) {
      const double each = SecondsSince(t0) / static_cast<double>(loaded);
      for (size_t i = 0; i < loaded; ++i) options_.observer->OnTileLoaded(each);
    }
    EnforceBudget(holding);
    // A reader's tiles go again once it is done; the worker enforces after its Apply.
    if (holding == nullptr) pin.EnforceOnRelease(this);
  }
  return pin;
}

void MapRegistry::EnforceBudget(const MapEntry* holding) {
  const uint64_t budget = options_.memory_budget_bytes;
  if (budget == 0) return;
  std::unique_lock<std::mutex> one(budget_mu_, std::try_to_lock);
  if (!one.owns_lock()) return;  // another call is evicting
  struct Candidate {
    std::shared_ptr<MapEntry> entry;
    TileResidency tile;
  };
  std::vector<Candidate> resident;
  uint64_t total = 0;
  for (const std::shared_ptr<MapEntry>& e : List()) {
    if (!e->unavailable.ok()) continue;
    std::shared_lock lock(e->map_mu);
    if (!e->map) continue;
    for (const TileResidency& t : e->map->Residency()) {
      if (!t.resident) continue;
      total += t.bytes;
      resident.push_back({e, t});
    }
  }
  if (total <= budget) return;
  // Least recently used first (one use clock for all maps).
  std::sort(resident.begin(), resident.end(), [](const Candidate& a, const Candidate& b) {
    return a.tile.last_used < b.tile.last_used;
  });
  bool any_evicted = false;
  std::map<MapEntry*, std::vector<std::pair<TileKey, size_t>>> victims;  // key, bytes
  std::map<MapEntry*, std::shared_ptr<MapEntry>> entries;
  uint64_t freed = 0;
  for (const Candidate& c : resident) {
    if (total - freed <= budget) break;
    {
      std::lock_guard<std::mutex> s(c.entry->state_mu);
      if (c.entry->pinned.count(c.tile.key)) continue;
    }
    victims[c.entry.get()].push_back({c.tile.key, c.tile.bytes});
    entries[c.entry.get()] = c.entry;
    freed += c.tile.bytes;
  }
  for (auto& [raw, keys] : victims) {
    const std::shared_ptr<MapEntry>& e = entries[raw];
    bool dirty = false;
    {
      std::lock_guard<std::mutex> s(e->state_mu);
      for (const auto& [k, bytes] : keys) dirty = dirty || e->dirty_tiles.count(k) > 0;
    }
    if (dirty && !replicated_) {
      // Written first, through the checkpoint (tiles and scan states in one atomic step), by
      // whoever holds the map: the caller, or this call when the map is free.
      bool took = false;
      if (raw != holding) {
        // Only a map no worker holds or is about to take (a queued scan makes it ready: the
        // worker checkpoints it then, and the next enforcement evicts).
        std::lock_guard<std::mutex> s(e->state_mu);
        if (!e->busy && !e->deleted && e->queue.empty()) took = e->busy = true;
      }
      if (raw == holding || took) {
        Status s = Checkpoint(e);
        if (!s.ok()) {
          spdlog::error("map '{}': checkpoint before eviction failed (its dirty tiles stay): {}",
                        e->name, s.ToString());
        }
      }
      if (took) ReleaseHeld(e, /*scan_done=*/false);  // as a worker releases a map
    }
    size_t evicted = 0;
    {
      std::unique_lock lock(e->map_mu);
      std::lock_guard<std::mutex> s(e->state_mu);
      if (e->deleted || !e->map) continue;
      for (const auto& [k, bytes] : keys) {
        // Still dirty (not written) or pinned since: kept.
        if (e->dirty_tiles.count(k) || e->pinned.count(k)) continue;
        if (e->map->Evict(k).ok()) {
          ++evicted;
          untrimmed_bytes_ += bytes;
        }
      }
    }
    e->tile_evictions += evicted;
    any_evicted = any_evicted || evicted > 0;
  }
  // The evicted tiles' pools go back to the system, not only to the allocator (the budget is
  // about the process's memory), once enough was freed: trimming costs page faults later.
  if (any_evicted && untrimmed_bytes_ >= kTrimBytes) {
    malloc_trim(0);
    untrimmed_bytes_ = 0;
  }
}

}  // namespace semmap::server
