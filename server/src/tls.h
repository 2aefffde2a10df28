// The server's TLS: the PEM files of --tls-cert, --tls-key and --tls-client-ca, checked with
// OpenSSL before gRPC sees them (gRPC would only log a failed handshake set-up and bind nothing),
// and the gRPC server credentials made from them.
#pragma once

#include <grpcpp/security/server_credentials.h>

#include <memory>
#include <string>

#include "semmap/mapstore/status.h"

namespace semmap::server {

struct TlsFiles {
  std::string cert_chain_pem;  // the server's certificate, then its intermediates
  std::string key_pem;         // its private key
  std::string client_ca_pem;   // empty: no client certificates; else required and verified
  std::string subject;         // the certificate's subject, for the start-up log line
};

/// Reads and checks the files: each exists and is PEM, the key belongs to the certificate, the
/// certificate has not expired, the client CA file holds at least one certificate.
/// INVALID_ARGUMENT (NOT_FOUND for a missing file) naming the flag and the file. Warns (log)
/// when the key file is readable by group or others. `client_ca` may be empty.
StatusOr<TlsFiles> LoadTlsFiles(const std::string& cert, const std::string& key,
                                const std::string& client_ca);

/// SSL server credentials from `files`: TLS 1.2+ as gRPC negotiates it; with a client CA,
/// clients must present a certificate it signed (mTLS) or the handshake fails.
std::shared_ptr<grpc::ServerCredentials> MakeServerCredentials(const TlsFiles& files);

}  // namespace semmap::server
