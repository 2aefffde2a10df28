#include "http_service.h"

#include <google/protobuf/util/json_util.h>
#include <spdlog/spdlog.h>

#include <nlohmann/json.hpp>

#include <algorithm>
#include <atomic>
#include <charconv>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <map>
#include <mutex>
#include <set>
#include <shared_mutex>
#include <thread>

#include "auth.h"
#include "call_tracker.h"
#include "grpc_status.h"
#include "map_service.h"
#include "semmap/mapstore/byte_io.h"
#include "semmap/mapstore/keys.h"
#include "static_assets.h"

// Last: httplib.h includes <resolv.h>, whose macro `_res` breaks Eigen's headers included after it.
#include <httplib.h>

namespace semmap::server {

namespace {

using nlohmann::json;

// The depth of the coarse walk that finds a map's extent for the listing: 2^6 voxels a side per
// node, so the walk visits few nodes even for a large map.
constexpr uint32_t kExtentDepth = 10;

// With the parameter, cpp-httplib leaves the answer uncompressed (StaticAssets::ContentType).
constexpr const char* kJson = "application/json; charset=utf-8";

// The HTTP status of a gRPC status: the mapping of gRPC's own HTTP guidance, with 429 for a
// refusal that a retry can cure (no free slot).
int HttpCodeOf(grpc::StatusCode c) {
  switch (c) {
    case grpc::StatusCode::OK:
      return 200;
    case grpc::StatusCode::INVALID_ARGUMENT:
    case grpc::StatusCode::OUT_OF_RANGE:
      return 400;
    case grpc::StatusCode::UNAUTHENTICATED:
      return 401;
    case grpc::StatusCode::PERMISSION_DENIED:
      return 403;
    case grpc::StatusCode::NOT_FOUND:
      return 404;
    case grpc::StatusCode::ALREADY_EXISTS:
    case grpc::StatusCode::FAILED_PRECONDITION:
      return 409;
    case grpc::StatusCode::RESOURCE_EXHAUSTED:
      return 429;
    case grpc::StatusCode::UNAVAILABLE:
    case grpc::StatusCode::CANCELLED:
      return 503;
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return 504;
    default:
      return 500;
  }
}

void SendError(httplib::Response& res, const grpc::Status& s) {
  res.status = HttpCodeOf(s.error_code());
  if (res.status == 401) res.set_header("WWW-Authenticate", "Bearer realm=\"semmap\"");
  if (res.status == 429) res.set_header("Retry-After", "1");
  const json body = {
      {"error", {{"code", GrpcCodeName(s.error_code())}, {"message", s.error_message()}}}};
  res.set_content(body.dump(), kJson);
}

void SendError(httplib::Response& res, const Status& s) { SendError(res, ToGrpcStatus(s)); }

grpc::Status BadParameter(const std::string& message) {
  return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, message);
}

// The query parameters of one request, each read at most once; Unknown() names one that no
// reader asked for (a misspelt parameter is an error, not silently ignored).
class Params {
 public:
  explicit Params(const httplib::Request& req) : req_(req) {}

  bool Has(const std::string& name) {
    seen_.insert(name);
    return req_.has_param(name.c_str());
  }
  std::string Text(const std::string& name) {
    seen_.insert(name);
    if (req_.get_param_value_count(name.c_str()) > 1) {
      bad_ = "parameter '" + name + "' is given more than once";
    }
    return req_.get_param_value(name.c_str());
  }
  // A finite number in [lo, hi].
  double Number(const std::string& name, double fallback, double lo, double hi) {
    if (!Has(name)) return fallback;
    const std::string t = Text(name);
    double v = 0;
    const auto r = std::from_chars(t.data(), t.data() + t.size(), v);
    if (r.ec != std::errc() || r.ptr != t.data() + t.size() || !std::isfinite(v) || v < lo ||
        v > hi) {
      Fail("parameter '" + name + "' must be a number in [" + Format(lo) + ", " + Format(hi) +
           "] (got '" + Quoted(t).substr(1, Quoted(t).size() - 2) + "')");
      return fallback;
    }
    return v;
  }
  uint64_t Integer(const std::string& name, uint64_t fallback, uint64_t hi) {
    if (!Has(name)) return fallback;
    const std::string t = Text(name);
    uint64_t v = 0;
    const auto r = std::from_chars(t.data(), t.data() + t.size(), v);
    if (r.ec != std::errc() || r.ptr != t.data() + t.size() || v > hi) {
      Fail("parameter '" + name + "' must be an integer in [0, " + std::to_string(hi) + "] (got " +
           Quoted(t) + ")");
      return fallback;
    }
    return v;
  }
  bool Flag(const std::string& name) {
    if (!Has(name)) return false;
    const std::string t = Text(name);
    if (t == "1" || t == "true") return true;
    if (t != "0" && t != "false") Fail("parameter '" + name + "' must be 0, 1, true or false");
    return false;
  }
  // x,y,z: three finite numbers (metres).
  bool Vec3(const std::string& name, v1::Vec3* out) {
    if (!Has(name)) {
      Fail("parameter '" + name + "' is required: x,y,z in metres");
      return false;
    }
    const std::string t = Text(name);
    double xyz[3];
    const char* p = t.data();
    const char* end = t.data() + t.size();
    for (int i = 0; i < 3; ++i) {
      const auto r = std::from_chars(p, end, xyz[i]);
      const bool sep_ok = i < 2 ? (r.ptr < end && *r.ptr == ',') : r.ptr == end;
      if (r.ec != std::errc() || !sep_ok || !std::isfinite(xyz[i])) {
        Fail("parameter '" + name + "' must be x,y,z: three finite numbers in metres (got " +
             Quoted(t) + ")");
        return false;
      }
      p = r.ptr + 1;
    }
    out->set_x(xyz[0]);
    out->set_y(xyz[1]);
    out->set_z(xyz[2]);
    return true;
  }
  // The first problem: a bad value, or a parameter no reader asked for.
  grpc::Status Check() const {
    if (!bad_.empty()) return BadParameter(bad_);
    for (const auto& [name, value] : req_.params) {
      if (seen_.count(name) == 0) {
        return BadParameter("unknown parameter " + Quoted(name) + "; this call takes " + Known());
      }
    }
    return grpc::Status::OK;
  }

 private:
  void Fail(const std::string& m) {
    if (bad_.empty()) bad_ = m;
  }
  static std::string Format(double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%g", v);
    return buf;
  }
  std::string Known() const {
    std::string out;
    for (const std::string& s : seen_) out += (out.empty() ? "" : ", ") + s;
    return out.empty() ? "none" : out;
  }

  const httplib::Request& req_;
  std::set<std::string> seen_;
  std::string bad_;
};

// `listen` as host and port: "HOST:PORT" or "[V6]:PORT".
StatusOr<std::pair<std::string, int>> SplitListen(const std::string& listen) {
  const size_t colon = listen.rfind(':');
  if (colon == std::string::npos || colon + 1 == listen.size() || listen.rfind("unix", 0) == 0) {
    return Status::InvalidArgument("--http-listen must be HOST:PORT (got " + Quoted(listen) + ")");
  }
  std::string host = listen.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') {
    host = host.substr(1, host.size() - 2);
  }
  if (host.empty()) host = "0.0.0.0";
  int port = -1;
  const std::string p = listen.substr(colon + 1);
  const auto r = std::from_chars(p.data(), p.data() + p.size(), port);
  if (r.ec != std::errc() || r.ptr != p.data() + p.size() || port < 0 || port > 65535) {
    return Status::InvalidArgument("--http-listen: the port must be 0..65535 (got " + Quoted(p) +
                                   ")");
  }
  return std::make_pair(host, port);
}

// The world box [min, max) of tile `t` (a key of the map's `tile_depth`, keys.h) at `res_m`: the
// one place here that knows a tile's extent (the change feed's boxes, the listing's extent).
std::pair<Eigen::Vector3d, Eigen::Vector3d> TileBox(const TileKey& t, int tile_depth,
                                                    double res_m) {
  const GlobalKey first = NodeMinCorner(t, kTreeDepth - tile_depth);
  const Eigen::Vector3d lo =
      Eigen::Vector3d(static_cast<double>(first.x), static_cast<double>(first.y),
                      static_cast<double>(first.z)) *
      res_m;
  return {lo,
          lo + Eigen::Vector3d::Constant(static_cast<double>(int64_t{1} << tile_depth) * res_m)};
}

std::string ProtoToJson(const google::protobuf::Message& m) {
  google::protobuf::util::JsonPrintOptions o;
  o.preserve_proto_field_names = true;
  o.always_print_primitive_fields = true;
  std::string out;
  (void)google::protobuf::util::MessageToJsonString(m, &out, o);
  return out;
}

class HttpServiceImpl final : public HttpService {
 public:
  HttpServiceImpl(MapServiceImpl* service, const HttpOptions& o) : service_(service), options_(o) {}
  ~HttpServiceImpl() override { Stop(); }

  Status Start() {
    SEMMAP_ASSIGN_OR_RETURN(auto host_port, SplitListen(options_.listen));
    if (!options_.tls_cert.empty()) {
      server_ = std::make_unique<httplib::SSLServer>(
          options_.tls_cert.c_str(), options_.tls_key.c_str(),
          options_.tls_client_ca.empty() ? nullptr : options_.tls_client_ca.c_str());
    } else {
      server_ = std::make_unique<httplib::Server>();
    }
    if (!server_->is_valid()) {
      return Status::IoError("--http-listen: cannot set up TLS with --tls-cert " +
                             options_.tls_cert);
    }
    // Long polls of the change feed hold a thread each while they wait.
    server_->new_task_queue = [] { return new httplib::ThreadPool(16); };
    server_->set_payload_max_length(size_t{1} << 20);
    server_->set_read_timeout(10, 0);
    server_->set_write_timeout(30, 0);
    Routes();
    if (host_port.second == 0) {
      port_ = server_->bind_to_any_port(host_port.first.c_str());
    } else if (server_->bind_to_port(host_port.first.c_str(), host_port.second)) {
      port_ = host_port.second;
    }
    if (port_ <= 0) return Status::IoError("cannot listen on --http-listen " + options_.listen);
    thread_ = std::thread([this] { server_->listen_after_bind(); });
    return Status::Ok();
  }

  int port() const override { return port_; }

  void Stop() override {
    std::lock_guard<std::mutex> lock(stop_mu_);
    stopping_ = true;
    if (server_) server_->stop();
    if (thread_.joinable()) thread_.join();
  }

 private:
  bool Cancelled() const { return stopping_ || service_->shutting_down(); }
  CallContext Call() const {
    return CallContext{nullptr, [this] { return Cancelled(); }};
  }

  // The request's `Authorization: Bearer TOKEN` checked as the gRPC metadata is, against the
  // rule of `rpc` (and `map` for the calls about one map). Refusals are logged like the RPCs'.
  StatusOr<Caller> Authorize(const httplib::Request& req, Rpc rpc, std::string_view map) const {
    const Authorizer* auth = service_->authorizer();
    if (auth == nullptr) return Caller::Unrestricted();
    StatusOr<Caller> who = Caller::Unrestricted();
    const size_t headers = req.get_header_value_count("Authorization");
    if (headers > 1) {
      who = Status::Unauthenticated("the request carries more than one Authorization header");
    } else {
      const std::string value = req.get_header_value("Authorization");
      const std::string_view v(value);
      who = auth->Authorize(headers == 1 ? &v : nullptr, rpc, map);
    }
    if (!who.ok()) {
      spdlog::warn("refused HTTP {} {} ({}{}) from {}: {}", req.method, Quoted(req.path),
                   RuleFor(rpc).name, map.empty() ? "" : " " + Quoted(map), req.remote_addr,
                   who.status().ToString());
    }
    return who;
  }

  void Routes() {
    httplib::Server& s = *server_;
    const std::string assets = options_.assets_dir;
    // The page and its bundle from memory, gzip-compressed and with ETags (static_assets.h);
    // registered after the API's routes (below), which cpp-httplib tries first.
    const bool have_page =
        !assets.empty() && std::filesystem::exists(std::filesystem::path(assets) / "index.html");
    if (have_page) {
      assets_ = std::make_unique<StaticAssets>(assets);
      spdlog::info("viewer page from {}", assets);
    } else {
      s.Get("/", [](const httplib::Request&, httplib::Response& res) {
        res.status = 404;
        res.set_content(
            "semmapd: the viewer's page was not built (npm was missing at build time, or "
            "--http-assets names no folder with index.html); the HTTP API under /api/v1/ "
            "works.\n",
            "text/plain");
      });
    }
    s.Get("/api/v1/maps",
          [this](const httplib::Request& req, httplib::Response& res) { ListMaps(req, res); });
    s.Get(R"(/api/v1/maps/([^/]+)/voxels)",
          [this](const httplib::Request& req, httplib::Response& res) { Voxels(req, res); });
    s.Get(R"(/api/v1/maps/([^/]+)/voxel)",
          [this](const httplib::Request& req, httplib::Response& res) { Voxel(req, res); });
    s.Get(R"(/api/v1/maps/([^/]+)/changes)",
          [this](const httplib::Request& req, httplib::Response& res) { Changes(req, res); });
    s.Post(R"(/api/v1/maps/([^/]+)/traversable)",
           [this](const httplib::Request& req, httplib::Response& res) { Traversable(req, res); });
    s.Post(R"(/api/v1/maps/([^/]+)/plan)",
           [this](const httplib::Request& req, httplib::Response& res) { Plan(req, res); });
    if (assets_) {
      s.Get(R"(/(?!api/).*)",
            [this](const httplib::Request& req, httplib::Response& res) { Asset(req, res); });
    }
  }

  // GET of a file of the page (StaticAssets: gzip when the browser takes it, ETag, 304).
  void Asset(const httplib::Request& req, httplib::Response& res) {
    const std::string accept = req.get_header_value("Accept-Encoding");
    const AssetAnswer a = assets_->Get(req.path, req.get_header_value("If-None-Match"),
                                       accept.find("gzip") != std::string::npos);
    res.status = a.status;
    if (a.status == 404) {
      res.set_content("not found\n", "text/plain");
      return;
    }
    res.set_header("ETag", a.etag);
    res.set_header("Cache-Control", a.cache_control);
    res.set_header("Vary", "Accept-Encoding");
    if (!a.body) return;  // 304
    if (!a.content_encoding.empty()) res.set_header("Content-Encoding", a.content_encoding);
    res.set_content(*a.body, a.content_type);
  }

  // GET /api/v1/maps: ListMaps as JSON, each map with its extent.
  void ListMaps(const httplib::Request& req, httplib::Response& res) {
    Params params(req);
    if (auto bad = params.Check(); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kListMaps, "");
    if (!caller.ok()) return SendError(res, caller.status());
    v1::ListMapsResponse maps;
    if (auto s = service_->ListMapsAs(*caller, &maps); !s.ok()) return SendError(res, s);
    json out = json::parse(ProtoToJson(maps));
    for (json& m : out["maps"]) {
      if (m.value("unavailable", false)) continue;
      const std::string name = m["name"];
      if (auto extent = Extent(name); extent.is_object()) m["extent"] = extent;
    }
    res.set_content(out.dump(), kJson);
  }

  // The box of a map's occupied voxels, from a coarse walk through QueryRegion's own code (the
  // same lock and slots); null when the map holds none.
  json Extent(const std::string& name) {
    auto entry = service_->registry()->Get(name);
    if (!entry.ok()) return nullptr;
    std::vector<TileKey> tiles;
    double res_m = 0;
    int tile_depth = 0;
    {
      std::shared_lock lock((*entry)->map_mu);
      tiles = (*entry)->map->Tiles();
      res_m = (*entry)->map->resolution();
      tile_depth = (*entry)->map->tile_depth();
    }
    if (tiles.empty()) return nullptr;
    v1::QueryRegionRequest q;
    q.set_map(name);
    auto [lo, hi] = TileBox(tiles.front(), tile_depth, res_m);
    for (const TileKey& t : tiles) {
      const auto [tlo, thi] = TileBox(t, tile_depth, res_m);
      lo = lo.cwiseMin(tlo);
      hi = hi.cwiseMax(thi);
    }
    q.mutable_min()->set_x(lo.x());
    q.mutable_min()->set_y(lo.y());
    q.mutable_min()->set_z(lo.z());
    q.mutable_max()->set_x(hi.x());
    q.mutable_max()->set_y(hi.y());
    q.mutable_max()->set_z(hi.z());
    q.set_depth(kExtentDepth);
    q.set_exclude_free(true);
    Eigen::Vector3d bmin = Eigen::Vector3d::Constant(std::numeric_limits<double>::infinity());
    Eigen::Vector3d bmax = -bmin;
    int page = 0;
    uint64_t seq = 0;
    const grpc::Status s = service_->QueryRegionOn(
        q, Call(),
        [&](const VoxelInfo& v) {
          const Eigen::Vector3d h = Eigen::Vector3d::Constant(v.size_m / 2);
          bmin = bmin.cwiseMin(v.center_m - h);
          bmax = bmax.cwiseMax(v.center_m + h);
          return true;
        },
        &page, &seq);
    if (!s.ok() || !std::isfinite(bmin.x())) return nullptr;
    return json{{"min", {bmin.x(), bmin.y(), bmin.z()}}, {"max", {bmax.x(), bmax.y(), bmax.z()}}};
  }

  // GET /api/v1/maps/NAME/voxels: one page of QueryRegion in the binary layout of
  // kVoxelPageMagic; `offset` voxels of the walk are skipped.
  void Voxels(const httplib::Request& req, httplib::Response& res) {
    const std::string map = req.matches[1];
    Params params(req);
    v1::QueryRegionRequest q;
    q.set_map(map);
    params.Vec3("min", q.mutable_min());
    params.Vec3("max", q.mutable_max());
    q.set_depth(static_cast<uint32_t>(params.Integer("depth", 0, kTreeDepth)));
    // page_size is checked against --max-region-page by QueryRegion's own validation.
    q.set_page_size(static_cast<uint32_t>(
        params.Integer("page_size", 0, std::numeric_limits<uint32_t>::max())));
    const uint64_t offset = params.Integer("offset", 0, std::numeric_limits<uint64_t>::max());
    q.set_exclude_free(params.Flag("exclude_free"));
    q.set_exclude_occupied(params.Flag("exclude_occupied"));
    if (params.Has("class_id")) {
      q.set_class_id(static_cast<int32_t>(params.Integer("class_id", 0, kNoLabel - 1)));
    }
    q.set_min_class_prob(static_cast<float>(params.Number("min_class_prob", 0, 0, 1)));
    if (auto bad = params.Check(); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kQueryRegion, map);
    if (!caller.ok()) return SendError(res, caller.status());

    std::vector<float> centres, sizes;
    std::vector<uint16_t> classes;
    std::vector<uint8_t> occupancy, states;
    uint64_t skipped = 0;
    bool more = false;
    int page = 0;
    uint64_t seq = 0;
    const grpc::Status s = service_->QueryRegionOn(
        q, Call(),
        [&](const VoxelInfo& v) {
          if (skipped < offset) {
            ++skipped;
            return true;
          }
          if (sizes.size() == static_cast<size_t>(page)) {
            more = true;
            return false;
          }
          centres.push_back(static_cast<float>(v.center_m.x()));
          centres.push_back(static_cast<float>(v.center_m.y()));
          centres.push_back(static_cast<float>(v.center_m.z()));
          sizes.push_back(static_cast<float>(v.size_m));
          classes.push_back(v.argmax < 0 ? kVoxelPageNoClass : static_cast<uint16_t>(v.argmax));
          occupancy.push_back(static_cast<uint8_t>(std::lround(v.occupancy * 255.0)));
          states.push_back(static_cast<uint8_t>(v.state));
          return true;
        },
        &page, &seq);
    if (!s.ok()) return SendError(res, s);
    const uint32_t n = static_cast<uint32_t>(sizes.size());
    ByteWriter w;
    w.Reserve(kVoxelPageHeaderBytes + size_t{n} * 20);
    w.Bytes(std::string_view(kVoxelPageMagic, 4));
    w.U32(kVoxelPageVersion);
    w.U32(n);
    w.U32(more ? 1 : 0);
    w.U64(seq);
    w.U64(offset + n);
    for (float f : centres) w.F32(f);
    for (float f : sizes) w.F32(f);
    for (uint16_t c : classes) w.U16(c);
    for (uint8_t o : occupancy) w.U8(o);
    for (uint8_t st : states) w.U8(st);
    res.set_header("X-Semmap-Integrated-Seq", std::to_string(seq));
    res.set_content(std::move(w).Take(), "application/octet-stream");
  }

  // GET /api/v1/maps/NAME/voxel?at=x,y,z: QueryPoints for one point, as JSON with class names.
  void Voxel(const httplib::Request& req, httplib::Response& res) {
    const std::string map = req.matches[1];
    Params params(req);
    v1::Vec3 at;
    params.Vec3("at", &at);
    v1::QueryPointsRequest q;
    q.set_map(map);
    q.add_xyz(at.x());
    q.add_xyz(at.y());
    q.add_xyz(at.z());
    q.set_depth(static_cast<uint32_t>(params.Integer("depth", 0, kTreeDepth)));
    // top_labels is checked by QueryPoints' own validation (at most 32).
    q.set_top_labels(static_cast<uint32_t>(
        params.Integer("top_labels", 0, std::numeric_limits<uint32_t>::max())));
    if (auto bad = params.Check(); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kQueryPoints, map);
    if (!caller.ok()) return SendError(res, caller.status());
    v1::QueryPointsResponse r;
    if (auto s = service_->QueryPointsOn(q, Call(), &r); !s.ok()) return SendError(res, s);
    auto entry = service_->registry()->Get(map);
    if (!entry.ok()) return SendError(res, entry.status());
    const LabelSchema& schema = (*entry)->options.schema;
    auto class_name = [&](int id) -> json {
      if (id < 0 || static_cast<size_t>(id) >= schema.size()) return nullptr;
      return schema.classes()[static_cast<size_t>(id)].name;
    };
    static const char* kStates[] = {"unknown", "free", "occupied"};
    json labels = json::array();
    for (int k = 0; k < static_cast<int>(r.label_counts(0)); ++k) {
      const int id = static_cast<int>(r.label_ids(k));
      labels.push_back({{"id", id}, {"name", class_name(id)}, {"prob", r.label_probs(k)}});
    }
    const int state = std::clamp(static_cast<int>(r.state(0)), 0, 2);
    const json out = {{"map", map},
                      {"at", {at.x(), at.y(), at.z()}},
                      {"state", kStates[state]},
                      {"occupancy", r.occupancy(0)},
                      {"argmax", r.argmax(0)},
                      {"argmax_name", class_name(r.argmax(0))},
                      {"entropy_nats", r.entropy(0)},
                      {"depth", r.depth(0)},
                      {"labels", labels},
                      {"integrated_seq", r.integrated_seq()}};
    res.set_content(out.dump(), kJson);
  }

  // A POST body in the proto's JSON mapping, naming the path's map or none.
  template <typename Request>
  grpc::Status ParseBody(const httplib::Request& req, const std::string& map, Request* out) {
    if (!req.params.empty()) {
      return BadParameter("this call takes no query parameters: the request is the JSON body");
    }
    google::protobuf::util::JsonParseOptions o;
    o.ignore_unknown_fields = false;
    const std::string body = req.body.empty() ? "{}" : req.body;
    const auto s = google::protobuf::util::JsonStringToMessage(body, out, o);
    if (!s.ok()) return BadParameter("the JSON body: " + std::string(s.message()));
    if (!out->map().empty() && out->map() != map) {
      return BadParameter("the body's map " + Quoted(out->map()) + " is not the path's " +
                          Quoted(map));
    }
    out->set_map(map);
    return grpc::Status::OK;
  }

  // POST /api/v1/maps/NAME/traversable: ExtractTraversable's pages merged into one JSON page
  // (at most --max-region-page cells: a larger answer is refused, naming the limit).
  void Traversable(const httplib::Request& req, httplib::Response& res) {
    const std::string map = req.matches[1];
    v1::ExtractTraversableRequest q;
    if (auto bad = ParseBody(req, map, &q); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kExtractTraversable, map);
    if (!caller.ok()) return SendError(res, caller.status());
    const uint64_t max_cells = static_cast<uint64_t>(service_->limits().max_region_page);
    v1::TraversablePage all;
    grpc::Status too_many = grpc::Status::OK;
    const grpc::Status s =
        service_->ExtractTraversableOn(q, Call(), [&](const v1::TraversablePage& p) {
          if (p.has_summary() && p.summary().cells_sent() > max_cells) {
            too_many = grpc::Status(
                grpc::StatusCode::OUT_OF_RANGE,
                "the answer would hold " + std::to_string(p.summary().cells_sent()) +
                    " cells; the HTTP API sends at most " + std::to_string(max_cells) +
                    " (--max-region-page): ask for a smaller box (min, max) or traversable_only");
            return false;
          }
          all.MergeFrom(p);
          return true;
        });
    if (!too_many.ok()) return SendError(res, too_many);
    if (!s.ok()) return SendError(res, s);
    res.set_content(ProtoToJson(all), kJson);
  }

  // POST /api/v1/maps/NAME/plan: PlanPath, request and answer in the proto's JSON mapping.
  void Plan(const httplib::Request& req, httplib::Response& res) {
    const std::string map = req.matches[1];
    v1::PlanPathRequest q;
    if (auto bad = ParseBody(req, map, &q); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kPlanPath, map);
    if (!caller.ok()) return SendError(res, caller.status());
    v1::PlanPathResponse r;
    if (auto s = service_->PlanPathOn(q, Call(), &r); !s.ok()) return SendError(res, s);
    res.set_content(ProtoToJson(r), kJson);
  }

  // GET /api/v1/maps/NAME/changes?after_seq=N&timeout_s=T: a long poll on the map's change
  // notifications (those WatchMap streams): answers as soon as a scan after N is integrated or
  // failed, or after T seconds with no event.
  void Changes(const httplib::Request& req, httplib::Response& res) {
    const std::string map = req.matches[1];
    Params params(req);
    const uint64_t after = params.Integer("after_seq", 0, std::numeric_limits<uint64_t>::max());
    const double timeout_s = params.Number("timeout_s", 20.0, 0.0, options_.max_poll_s);
    if (auto bad = params.Check(); !bad.ok()) return SendError(res, bad);
    auto caller = Authorize(req, Rpc::kWatchMap, map);
    if (!caller.ok()) return SendError(res, caller.status());
    auto entry = service_->registry()->Get(map);
    if (!entry.ok()) return SendError(res, entry.status().WithContext("map"));
    MapEntry& e = **entry;
    const auto deadline = std::chrono::steady_clock::now() +
                          std::chrono::milliseconds(static_cast<int64_t>(timeout_s * 1000));
    json events = json::array();
    uint64_t integrated = 0;
    bool tiles_unknown = false;
    {
      std::unique_lock<std::mutex> lock(e.state_mu);
      // In steps, so that a shutdown ends the wait.
      while (e.integrated_seq <= after && !e.deleted && !Cancelled() &&
             std::chrono::steady_clock::now() < deadline) {
        e.changed.wait_for(lock, std::chrono::milliseconds(200));
      }
      if (e.deleted) {
        return SendError(res, grpc::Status(grpc::StatusCode::NOT_FOUND, "the map was deleted"));
      }
      integrated = e.integrated_seq;
      // The in-memory window holds the last scans' changed tiles; a client further behind
      // learns that some tiles are unknown and reads its view again.
      tiles_unknown = integrated > after &&
                      (e.recent_changes.empty() || e.recent_changes.front().seq > after + 1);
      // Each tile also as its box in metres, so that a client needs no knowledge of the tile
      // size to re-read only what intersects a change.
      const double res_m = e.options.resolution_m;
      for (const MapEntry::Change& c : e.recent_changes) {
        if (c.seq <= after) continue;
        json tiles = json::array(), boxes = json::array();
        for (const TileKey& t : c.tiles) {
          tiles.push_back({t.x, t.y, t.z});
          const auto [lo, hi] = TileBox(t, e.options.tile_depth, res_m);
          boxes.push_back({lo.x(), lo.y(), lo.z(), hi.x(), hi.y(), hi.z()});
        }
        events.push_back(
            {{"seq", c.seq},
             {"state", c.state.status == ScanStatus::kIntegrated ? "integrated" : "failed"},
             {"tiles", tiles},
             {"boxes", boxes}});
      }
    }
    const json out = {{"map", map},
                      {"integrated_seq", integrated},
                      {"tiles_unknown", tiles_unknown},
                      {"events", events}};
    res.set_content(out.dump(), kJson);
  }

  MapServiceImpl* service_;  // not owned; outlives this
  HttpOptions options_;
  std::unique_ptr<httplib::Server> server_;
  std::unique_ptr<StaticAssets> assets_;  // null: no page to serve
  std::thread thread_;
  int port_ = 0;
  std::mutex stop_mu_;
  std::atomic<bool> stopping_{false};
};

}  // namespace

StatusOr<std::unique_ptr<HttpService>> HttpService::Start(MapServiceImpl* service,
                                                          const HttpOptions& o) {
  auto self = std::make_unique<HttpServiceImpl>(service, o);
  SEMMAP_RETURN_IF_ERROR(self->Start());
  return std::unique_ptr<HttpService>(std::move(self));
}

std::string FindViewerAssets(const std::string& configured) {
  if (!configured.empty()) return configured;
  std::error_code ec;
  for (const char* dir : {SEMMAP_WEB_BUILD_DIR, SEMMAP_WEB_INSTALL_DIR}) {
    if (std::filesystem::exists(std::filesystem::path(dir) / "index.html", ec)) return dir;
  }
  return "";
}

}  // namespace semmap::server
