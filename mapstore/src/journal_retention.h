// Which raw scans a PruneJournal removes, decided the same way by every backend: each walks its
// retained raw scans oldest first and asks RetentionCut about each one until it says stop.
#pragma once

#include <cstdint>
#include <string>

#include "semmap/mapstore/store.h"

namespace semmap::internal {

class RetentionCut {
 public:
  /// `journal_bytes`: the map's MapStoreSizes::journal_bytes now; `first_queued`: the lowest
  /// sequence number in state kQueued (UINT64_MAX: none).
  RetentionCut(const JournalRetention& retention, uint64_t journal_bytes, uint64_t first_queued)
      : retention_(retention), kept_bytes_(journal_bytes), first_queued_(first_queued) {}

  /// Whether the raw scan `seq` (the oldest not yet decided) of `bytes` bytes, journaled at
  /// `appended_unix_ms`, is removed. After the first false every later scan is kept too: what
  /// stays is one range.
  bool Remove(uint64_t seq, uint64_t bytes, int64_t appended_unix_ms) {
    const bool over_bytes = retention_.max_bytes > 0 && kept_bytes_ > retention_.max_bytes;
    const bool too_old = retention_.max_age_ms > 0 &&
                         appended_unix_ms < retention_.now_unix_ms - retention_.max_age_ms;
    if (!over_bytes && !too_old) return false;
    // The limits want this scan gone, but it (or one before it) is not integrated and
    // checkpointed yet, or the caller holds it: kept, and the result says why.
    if (seq >= first_queued_) {
      result_.held_back = "raw scan " + std::to_string(seq) +
                          " and those after it are kept: scan " + std::to_string(first_queued_) +
                          " is not integrated and checkpointed yet";
      return false;
    }
    if (seq > retention_.through_seq) {
      result_.held_back =
          "raw scans after " + std::to_string(retention_.through_seq) + " are held by the caller";
      return false;
    }
    kept_bytes_ -= bytes;
    result_.bytes += bytes;
    ++result_.scans;
    result_.pruned_seq = seq;
    return true;
  }

  /// What was decided; pruned_seq is the last scan removed (0 when none was).
  const PruneResult& result() const { return result_; }

 private:
  const JournalRetention retention_;
  uint64_t kept_bytes_;
  const uint64_t first_queued_;
  PruneResult result_;
};

}  // namespace semmap::internal
