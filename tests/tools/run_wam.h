// Runs the real `wam` binary (WAM_CLI) with its exit code, stdout and stderr captured, for the tests that
// drive it end to end (cli_test, check_weights_test, interrupted_convert_test).
#pragma once

#include <sys/wait.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <ostream>
#include <sstream>
#include <string>
#include <vector>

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

inline std::string read_text_file(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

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

}  // namespace wam::testing
