// FaultFs, the fault-injecting rocksdb::FileSystem of the reliability tests: what a simulated
// power cut keeps (synced bytes, synced directory entries) and drops (everything else), the
// injected EIO / ENOSPC faults, and RocksDB itself over it.
#include "support/fault_fs.h"

#include <gtest/gtest.h>
#include <rocksdb/db.h>
#include <rocksdb/env.h>

#include <filesystem>
#include <fstream>
#include <sstream>

#include "mapstore/temp_dir.h"

namespace semmap::testing_util {
namespace {

using rocksdb::IOOptions;
using rocksdb::IOStatus;

std::string Slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

void Spit(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << bytes;
}

class FaultFsTest : public ::testing::Test {
 protected:
  std::unique_ptr<rocksdb::FSWritableFile> Create(const std::string& name) {
    std::unique_ptr<rocksdb::FSWritableFile> f;
    const IOStatus s = fs_->NewWritableFile(dir_.File(name), rocksdb::FileOptions(), &f, nullptr);
    EXPECT_TRUE(s.ok()) << s.ToString();
    return f;
  }
  IOStatus Append(rocksdb::FSWritableFile* f, const std::string& bytes) {
    return f->Append(bytes, IOOptions(), nullptr);
  }
  IOStatus Sync(rocksdb::FSWritableFile* f) { return f->Sync(IOOptions(), nullptr); }
  IOStatus SyncDir() {
    std::unique_ptr<rocksdb::FSDirectory> d;
    IOStatus s = fs_->NewDirectory(dir_.File(""), IOOptions(), &d, nullptr);
    if (!s.ok()) return s;
    return d->Fsync(IOOptions(), nullptr);
  }
  void Close(std::unique_ptr<rocksdb::FSWritableFile>* f) {
    ASSERT_TRUE((*f)->Close(IOOptions(), nullptr).ok());
    f->reset();
  }
  bool Exists(const std::string& name) { return std::filesystem::exists(dir_.File(name)); }
  std::string Read(const std::string& name) { return Slurp(dir_.File(name)); }
  void PowerLoss() {
    fs_->CutPower();
    const Status s = fs_->DropUnsyncedData();
    ASSERT_TRUE(s.ok()) << s.ToString();
    fs_->Reset();
  }

  TempDir dir_{"semmap_fault_fs"};
  std::shared_ptr<FaultFs> fs_ = std::make_shared<FaultFs>();
};

TEST_F(FaultFsTest, PowerCutKeepsSyncedBytesAndDropsTheUnsyncedTail) {
  auto f = Create("000001.log");
  ASSERT_TRUE(Append(f.get(), "synced.").ok());
  ASSERT_TRUE(Sync(f.get()).ok());
  ASSERT_TRUE(SyncDir().ok());
  ASSERT_TRUE(Append(f.get(), "written, never synced").ok());
  Close(&f);
  EXPECT_EQ(Read("000001.log"), "synced.written, never synced") << "before the cut, as written";
  EXPECT_EQ(fs_->DurableSize(dir_.File("000001.log")), std::optional<uint64_t>(7));
  PowerLoss();
  EXPECT_EQ(Read("000001.log"), "synced.");
}

TEST_F(FaultFsTest, NewFileVanishesUnlessItsDirectoryWasSynced) {
  auto a = Create("a.sst");
  ASSERT_TRUE(Append(a.get(), "aaaa").ok());
  ASSERT_TRUE(Sync(a.get()).ok());
  Close(&a);
  auto b = Create("b.sst");
  ASSERT_TRUE(Append(b.get(), "bbbb").ok());
  ASSERT_TRUE(Sync(b.get()).ok());
  Close(&b);
  ASSERT_TRUE(SyncDir().ok());  // both entries durable now
  auto c = Create("c.sst");     // synced data, unsynced entry
  ASSERT_TRUE(Append(c.get(), "cccc").ok());
  ASSERT_TRUE(Sync(c.get()).ok());
  Close(&c);
  PowerLoss();
  EXPECT_EQ(Read("a.sst"), "aaaa");
  EXPECT_EQ(Read("b.sst"), "bbbb");
  EXPECT_FALSE(Exists("c.sst")) << "its directory entry was never synced";
}

TEST_F(FaultFsTest, UnsyncedRenameIsUndoneAndSyncedOneKept) {
  Spit(dir_.File("CURRENT"), "MANIFEST-000001\n");  // on disk before: durable as it is
  auto tmp = Create("000002.dbtmp");
  ASSERT_TRUE(Append(tmp.get(), "MANIFEST-000002\n").ok());
  ASSERT_TRUE(Sync(tmp.get()).ok());
  Close(&tmp);
  ASSERT_TRUE(
      fs_->RenameFile(dir_.File("000002.dbtmp"), dir_.File("CURRENT"), IOOptions(), nullptr).ok());
  EXPECT_EQ(Read("CURRENT"), "MANIFEST-000002\n");
  PowerLoss();
  EXPECT_EQ(Read("CURRENT"), "MANIFEST-000001\n") << "the rename was never made durable";
  EXPECT_FALSE(Exists("000002.dbtmp")) << "nor was the temporary file's entry";

  // The same with the directory synced after the rename: the new name survives.
  tmp = Create("000003.dbtmp");
  ASSERT_TRUE(Append(tmp.get(), "MANIFEST-000003\n").ok());
  ASSERT_TRUE(Sync(tmp.get()).ok());
  Close(&tmp);
  ASSERT_TRUE(
      fs_->RenameFile(dir_.File("000003.dbtmp"), dir_.File("CURRENT"), IOOptions(), nullptr).ok());
  ASSERT_TRUE(SyncDir().ok());
  PowerLoss();
  EXPECT_EQ(Read("CURRENT"), "MANIFEST-000003\n");
  EXPECT_FALSE(Exists("000003.dbtmp"));
}

TEST_F(FaultFsTest, UnsyncedDeletionComesBackWithItsSyncedBytes) {
  auto f = Create("000007.log");
  ASSERT_TRUE(Append(f.get(), "kept").ok());
  ASSERT_TRUE(Sync(f.get()).ok());
  ASSERT_TRUE(Append(f.get(), " lost").ok());
  Close(&f);
  ASSERT_TRUE(SyncDir().ok());
  ASSERT_TRUE(fs_->DeleteFile(dir_.File("000007.log"), IOOptions(), nullptr).ok());
  EXPECT_FALSE(Exists("000007.log"));
  PowerLoss();
  ASSERT_TRUE(Exists("000007.log")) << "the deletion was never made durable";
  EXPECT_EQ(Read("000007.log"), "kept");
}

TEST_F(FaultFsTest, FilesWrittenBeforeItKnewThemAreDurableAsTheyWere) {
  Spit(dir_.File("OPTIONS-000005"), "old options");
  std::unique_ptr<rocksdb::FSWritableFile> f;
  ASSERT_TRUE(
      fs_->ReopenWritableFile(dir_.File("OPTIONS-000005"), rocksdb::FileOptions(), &f, nullptr)
          .ok());
  ASSERT_TRUE(Append(f.get(), " and more").ok());
  Close(&f);
  PowerLoss();
  EXPECT_EQ(Read("OPTIONS-000005"), "old options");
}

TEST_F(FaultFsTest, AfterTheCutEveryChangeFailsAndReadsStillWork) {
  auto f = Create("000001.log");
  ASSERT_TRUE(Append(f.get(), "x").ok());
  ASSERT_TRUE(Sync(f.get()).ok());
  ASSERT_TRUE(SyncDir().ok());
  fs_->CutPowerAfter(2);
  EXPECT_TRUE(Append(f.get(), "y").ok()) << "the first call of the countdown still works";
  EXPECT_FALSE(fs_->power_cut());
  IOStatus s = Sync(f.get());
  EXPECT_TRUE(s.IsIOError()) << s.ToString();
  EXPECT_NE(s.ToString().find("power cut"), std::string::npos) << s.ToString();
  EXPECT_TRUE(fs_->power_cut());
  EXPECT_TRUE(Append(f.get(), "z").IsIOError());
  EXPECT_TRUE(SyncDir().IsIOError());
  std::unique_ptr<rocksdb::FSWritableFile> g;
  EXPECT_TRUE(
      fs_->NewWritableFile(dir_.File("b"), rocksdb::FileOptions(), &g, nullptr).IsIOError());
  EXPECT_TRUE(
      fs_->RenameFile(dir_.File("000001.log"), dir_.File("c"), IOOptions(), nullptr).IsIOError());
  EXPECT_TRUE(fs_->DeleteFile(dir_.File("000001.log"), IOOptions(), nullptr).IsIOError());
  EXPECT_EQ(Read("000001.log"), "xy") << "reads see what was written";
  const Status open = fs_->DropUnsyncedData();
  EXPECT_EQ(open.code(), StatusCode::kFailedPrecondition) << "a writer is still open";
  Close(&f);
  {
    const Status d = fs_->DropUnsyncedData();
    ASSERT_TRUE(d.ok()) << d.ToString();
  }
  EXPECT_EQ(Read("000001.log"), "x");
  EXPECT_TRUE(fs_->power_cut()) << "the power stays off until Reset";
  fs_->Reset();
  f = Create("000002.log");
  EXPECT_TRUE(Append(f.get(), "back").ok());
  Close(&f);
}

TEST_F(FaultFsTest, NthWriteAndSyncFailWithTheChosenErrorOnTheChosenFiles) {
  auto wal = Create("000004.log");
  auto sst = Create("000005.sst");
  fs_->FailNth(FaultFs::Op::kWrite, 2, FaultFs::Error::kNoSpace, FaultFs::kWal);
  fs_->FailNth(FaultFs::Op::kSync, 1, FaultFs::Error::kIo, FaultFs::kTable);
  EXPECT_TRUE(Append(sst.get(), "t").ok()) << "table writes are not counted by the WAL fault";
  EXPECT_TRUE(Append(wal.get(), "1").ok());
  IOStatus s = Append(wal.get(), "2");
  EXPECT_TRUE(s.IsNoSpace()) << s.ToString();
  EXPECT_TRUE(Append(wal.get(), "3").ok()) << "one-shot";
  EXPECT_TRUE(Sync(wal.get()).ok());
  s = Sync(sst.get());
  EXPECT_TRUE(s.IsIOError() && !s.IsNoSpace()) << s.ToString();
  EXPECT_TRUE(Sync(sst.get()).ok());
  EXPECT_EQ(fs_->injected(), 2);
  EXPECT_EQ(fs_->writes(), 4);
  EXPECT_EQ(fs_->syncs(), 3);
  Close(&wal);
  Close(&sst);
  EXPECT_EQ(Read("000004.log"), "13") << "a failed append writes nothing";
}

TEST_F(FaultFsTest, FailAllLastsUntilReset) {
  auto f = Create("000001.log");
  fs_->FailAll(FaultFs::Op::kWrite, FaultFs::Error::kNoSpace);
  for (int i = 0; i < 3; ++i) EXPECT_TRUE(Append(f.get(), "x").IsNoSpace());
  EXPECT_TRUE(Sync(f.get()).ok()) << "syncs are not writes";
  fs_->Reset();
  EXPECT_TRUE(Append(f.get(), "y").ok());
  Close(&f);
  EXPECT_EQ(Read("000001.log"), "y");
}

// RocksDB over FaultFs: a write acknowledged with sync survives the cut, one written without
// sync does not. This is what makes FaultFs able to catch a store that forgets to sync.
TEST_F(FaultFsTest, RocksDbKeepsSyncedWritesAndLosesUnsyncedOnesAtAPowerCut) {
  const std::string db_dir = dir_.File("db");
  std::filesystem::create_directories(db_dir);
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs_);
  rocksdb::Options o;
  o.create_if_missing = true;
  o.env = env.get();
  rocksdb::WriteOptions synced;
  synced.sync = true;
  {
    rocksdb::DB* raw = nullptr;
    ASSERT_TRUE(rocksdb::DB::Open(o, db_dir, &raw).ok());
    std::unique_ptr<rocksdb::DB> db(raw);
    ASSERT_TRUE(db->Put(synced, "a", "1").ok());
    ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), "b", "2").ok());  // acknowledged, not synced
    ASSERT_TRUE(db->Put(synced, "c", "3").ok());
    ASSERT_TRUE(db->Put(rocksdb::WriteOptions(), "d", "4").ok());
    fs_->CutPower();
    (void)db->Close();
  }
  {
    const Status d = fs_->DropUnsyncedData();
    ASSERT_TRUE(d.ok()) << d.ToString();
  }
  fs_->Reset();
  rocksdb::DB* raw = nullptr;
  const rocksdb::Status open = rocksdb::DB::Open(o, db_dir, &raw);
  ASSERT_TRUE(open.ok()) << open.ToString();
  std::unique_ptr<rocksdb::DB> db(raw);
  std::string v;
  EXPECT_TRUE(db->Get(rocksdb::ReadOptions(), "a", &v).ok());
  EXPECT_TRUE(db->Get(rocksdb::ReadOptions(), "b", &v).ok())
      << "b went into the WAL before c's sync, which made it durable too";
  EXPECT_TRUE(db->Get(rocksdb::ReadOptions(), "c", &v).ok());
  EXPECT_TRUE(db->Get(rocksdb::ReadOptions(), "d", &v).IsNotFound())
      << "d was written after the last sync: the power cut drops it";
}

}  // namespace
}  // namespace semmap::testing_util
