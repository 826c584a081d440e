#include "base/atomic_file.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <system_error>

#include "base/error.h"

namespace wam {
namespace {

struct FdGuard {
  int fd;
  ~FdGuard() {
    if (fd >= 0) ::close(fd);
  }
};

}  // namespace

void AtomicFileSink::write(const void* data, size_t size) {
  const auto* bytes = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t written = ::write(fd_, bytes, size);
    if (written < 0) {
      if (errno == EINTR) continue;
      fail(where_, ": write failed: ", std::strerror(errno));
    }
    bytes += written;
    size -= size_t(written);
  }
}

void write_file_atomically(const std::filesystem::path& path, const std::function<void(AtomicFileSink&)>& fill) {
  // The bytes go to an unnamed file in the destination's directory (O_TMPFILE) that gets a name only once
  // complete and flushed, then is renamed over the destination: a process killed mid-write (SIGINT, SIGKILL,
  // a crash) leaves nothing behind. Where the filesystem has no O_TMPFILE, a named temporary beside the
  // destination, removed on any error (not on SIGKILL).
  const std::string where = path.string();
  const std::filesystem::path temp = where + ".tmp-" + std::to_string(::getpid());
  const std::string temp_where = temp.string();
  const std::filesystem::path dir = path.parent_path().empty() ? std::filesystem::path(".") : path.parent_path();
  FdGuard fd{::open(dir.c_str(), O_TMPFILE | O_WRONLY | O_CLOEXEC, 0644)};
  const bool unnamed = fd.fd >= 0;
  if (!unnamed) fd.fd = ::open(temp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd.fd < 0) fail(where, ": cannot create ", temp_where, ": ", std::strerror(errno));
  bool named = !unnamed;  // `temp` exists and must go on failure
  try {
    AtomicFileSink sink(fd.fd, temp_where);
    fill(sink);
    // Flushed before the rename so a crash cannot leave a complete-looking name over incomplete bytes.
    if (::fsync(fd.fd) != 0) fail(temp_where, ": fsync failed: ", std::strerror(errno));
    if (unnamed) {
      ::unlink(temp.c_str());  // left by a process of the same pid that was killed in the instant below
      const std::string self = "/proc/self/fd/" + std::to_string(fd.fd);
      if (::linkat(AT_FDCWD, self.c_str(), AT_FDCWD, temp.c_str(), AT_SYMLINK_FOLLOW) != 0)
        fail(where, ": cannot name the written file ", temp_where, ": ", std::strerror(errno));
      named = true;
    }
    const int closing = fd.fd;
    fd.fd = -1;
    if (::close(closing) != 0) fail(temp_where, ": close failed: ", std::strerror(errno));
    std::error_code ec;
    std::filesystem::rename(temp, path, ec);
    if (ec) fail(where, ": cannot rename ", temp_where, " into place: ", ec.message());
  } catch (...) {
    if (fd.fd >= 0) {
      ::close(fd.fd);
      fd.fd = -1;
    }
    if (named) ::unlink(temp.c_str());
    throw;
  }
}

void write_file_atomically(const std::filesystem::path& path, std::string_view bytes) {
  write_file_atomically(path, [&](AtomicFileSink& sink) { sink.write(bytes); });
}

}  // namespace wam
