// Runs the real `wam` binary (WAM_CLI) with its exit code, stdout and stderr captured, for the tests that
// drive it end to end (cli_test, check_weights_test, interrupted_convert_test, label_test); or in the
// background, to be killed part way.
#pragma once

#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <ostream>
#include <sstream>
#include <string>
#include <vector>

#include "base/text_file.h"

namespace wam::testing {

struct WamResult {
  int code = -1;
  std::string out, err;
};

inline std::ostream& operator<<(std::ostream& os, const WamResult& r) {
  return os << "exit " << r.code << "\n--- stdout\n" << r.out << "--- stderr\n" << r.err;
}

inline std::string shell_quote(const std::string& s) {
  std::string out = "'";
  for (char ch : s) out += ch == '\'' ? std::string("'\\''") : std::string(1, ch);
  return out + "'";
}

using wam::read_text_file;  // base/text_file.h: tests name it testing::read_text_file too

// `wam ARGS...`, each argument quoted; stdout and stderr go through files in `scratch`.
inline WamResult run_wam(const std::vector<std::string>& args, const std::filesystem::path& scratch) {
  std::string command = shell_quote(WAM_CLI);
  for (const std::string& a : args) command.append(" ").append(shell_quote(a));
  const std::filesystem::path out = scratch / "wam-stdout.txt", err = scratch / "wam-stderr.txt";
  command.append(" >").append(shell_quote(out.string())).append(" 2>").append(shell_quote(err.string())).append(" </dev/null");
  const int status = std::system(command.c_str());
  WamResult r;
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + (WIFSIGNALED(status) ? WTERMSIG(status) : 0);
  r.out = read_text_file(out);
  r.err = read_text_file(err);
  return r;
}

// `wam ARGS...` in the background, stdin and stdout /dev/null, stderr to `err`; returns its pid.
inline pid_t spawn_wam(const std::vector<std::string>& args, const std::filesystem::path& err) {
  const pid_t pid = ::fork();
  if (pid == 0) {
    const int null = ::open("/dev/null", O_RDWR);
    const int log = ::open(err.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(null, 0), ::dup2(null, 1), ::dup2(log, 2);
    std::vector<char*> argv = {const_cast<char*>(WAM_CLI)};
    for (const std::string& a : args) argv.push_back(const_cast<char*>(a.c_str()));
    argv.push_back(nullptr);
    ::execv(WAM_CLI, argv.data());
    ::_exit(127);
  }
  return pid;
}

}  // namespace wam::testing
