// SHA-256 digests (OpenSSL's libcrypto), of text-cache prompts (runtime/text_cache.h) and of the models a label
// file was computed on (runtime/label_file.h). In its own library, wam_sha256: a dependency of a static library
// reaches every program that links it, so the installed embedding package (wam_runtime and what it links)
// does not need libcrypto.
#pragma once

#include <filesystem>
#include <string>
#include <string_view>

namespace wam {

// The lowercase hex SHA-256 of `bytes`.
std::string sha256_hex(std::string_view bytes);
// The same of a file's bytes, read in pieces (a 12 GB bundle is never held in memory). Errors name the file.
std::string sha256_file_hex(const std::filesystem::path& path);

}  // namespace wam
