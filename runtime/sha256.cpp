#include "runtime/sha256.h"

#include <openssl/evp.h>

#include <fstream>
#include <memory>
#include <vector>

#include "base/error.h"

namespace wam {
namespace {

std::string hex(const unsigned char* digest, unsigned int size) {
  static const char* digits = "0123456789abcdef";
  std::string out;
  for (unsigned int i = 0; i < size; ++i) out += digits[digest[i] >> 4], out += digits[digest[i] & 15];
  return out;
}

}  // namespace

std::string sha256_hex(std::string_view bytes) {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int size = 0;
  if (EVP_Digest(bytes.data(), bytes.size(), digest, &size, EVP_sha256(), nullptr) != 1 || size != 32)
    fail("sha256: OpenSSL's EVP_Digest failed");
  return hex(digest, size);
}

std::string sha256_file_hex(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), ": cannot open it to hash it");
  std::unique_ptr<EVP_MD_CTX, void (*)(EVP_MD_CTX*)> ctx(EVP_MD_CTX_new(), EVP_MD_CTX_free);
  if (!ctx || EVP_DigestInit_ex(ctx.get(), EVP_sha256(), nullptr) != 1) fail("sha256: OpenSSL's EVP_DigestInit_ex failed");
  std::vector<char> buffer(size_t(4) << 20);
  while (in) {
    in.read(buffer.data(), std::streamsize(buffer.size()));
    if (in.bad()) fail(path.string(), ": read error while hashing it");
    if (in.gcount() > 0 && EVP_DigestUpdate(ctx.get(), buffer.data(), size_t(in.gcount())) != 1) fail("sha256: OpenSSL's EVP_DigestUpdate failed");
  }
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int size = 0;
  if (EVP_DigestFinal_ex(ctx.get(), digest, &size) != 1 || size != 32) fail("sha256: OpenSSL's EVP_DigestFinal_ex failed");
  return hex(digest, size);
}

}  // namespace wam
