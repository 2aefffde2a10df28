#include "tls.h"

#include <grpcpp/security/server_credentials.h>
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <fstream>
#include <sstream>

namespace semmap::server {
namespace {

StatusOr<std::string> ReadPem(const std::string& flag, const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound(flag + " " + path + ": cannot open the file");
  std::stringstream ss;
  ss << in.rdbuf();
  if (in.bad()) return Status::IoError(flag + " " + path + ": read failed");
  return ss.str();
}

struct BioDeleter {
  void operator()(BIO* b) const { BIO_free(b); }
};
struct X509Deleter {
  void operator()(X509* x) const { X509_free(x); }
};
struct KeyDeleter {
  void operator()(EVP_PKEY* k) const { EVP_PKEY_free(k); }
};
using BioPtr = std::unique_ptr<BIO, BioDeleter>;
using X509Ptr = std::unique_ptr<X509, X509Deleter>;
using KeyPtr = std::unique_ptr<EVP_PKEY, KeyDeleter>;

BioPtr MemBio(const std::string& s) {
  return BioPtr(BIO_new_mem_buf(s.data(), static_cast<int>(s.size())));
}

// The first certificate of a PEM text, or null.
X509Ptr FirstCert(const std::string& pem) {
  BioPtr bio = MemBio(pem);
  X509Ptr cert(PEM_read_bio_X509(bio.get(), nullptr, nullptr, nullptr));
  ERR_clear_error();  // OpenSSL's error queue is per thread; leave nothing for gRPC to find
  return cert;
}

std::string SubjectOf(X509* cert) {
  char buf[256];
  X509_NAME_oneline(X509_get_subject_name(cert), buf, sizeof buf);
  return buf;
}

}  // namespace

StatusOr<TlsFiles> LoadTlsFiles(const std::string& cert, const std::string& key,
                                const std::string& client_ca) {
  TlsFiles f;
  SEMMAP_ASSIGN_OR_RETURN(f.cert_chain_pem, ReadPem("--tls-cert", cert));
  SEMMAP_ASSIGN_OR_RETURN(f.key_pem, ReadPem("--tls-key", key));
  X509Ptr x509 = FirstCert(f.cert_chain_pem);
  if (!x509) {
    return Status::InvalidArgument("--tls-cert " + cert + ": holds no PEM certificate");
  }
  BioPtr key_bio = MemBio(f.key_pem);
  KeyPtr pkey(PEM_read_bio_PrivateKey(key_bio.get(), nullptr, nullptr, nullptr));
  ERR_clear_error();
  if (!pkey) {
    return Status::InvalidArgument("--tls-key " + key +
                                   ": holds no PEM private key (or it is encrypted: semmapd "
                                   "takes an unencrypted key file)");
  }
  if (X509_check_private_key(x509.get(), pkey.get()) != 1) {
    ERR_clear_error();
    return Status::InvalidArgument("--tls-key " + key + " does not belong to the certificate in " +
                                   "--tls-cert " + cert);
  }
  if (X509_cmp_current_time(X509_get0_notAfter(x509.get())) < 0) {
    return Status::InvalidArgument("--tls-cert " + cert + ": the certificate has expired");
  }
  f.subject = SubjectOf(x509.get());
  struct stat st {};
  if (::stat(key.c_str(), &st) == 0 && (st.st_mode & 077) != 0) {
    spdlog::warn("--tls-key {} is readable by other users (mode {:o}); chmod 600 it", key,
                 st.st_mode & 0777);
  }
  if (!client_ca.empty()) {
    SEMMAP_ASSIGN_OR_RETURN(f.client_ca_pem, ReadPem("--tls-client-ca", client_ca));
    if (!FirstCert(f.client_ca_pem)) {
      return Status::InvalidArgument("--tls-client-ca " + client_ca + ": holds no PEM certificate");
    }
  }
  return f;
}

std::shared_ptr<grpc::ServerCredentials> MakeServerCredentials(const TlsFiles& files) {
  grpc::SslServerCredentialsOptions o(
      files.client_ca_pem.empty() ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                  : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  o.pem_root_certs = files.client_ca_pem;
  o.pem_key_cert_pairs.push_back({files.key_pem, files.cert_chain_pem});
  return grpc::SslServerCredentials(o);
}

}  // namespace semmap::server
