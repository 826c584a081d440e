# ctest no_assert_in_engine: the library sources call no assert(), abort(), exit() or std::terminate. An
# assert vanishes in the Release build that users run, so a check behind one would not exist for them; the
# others take the embedding process down. Every such condition is a wam::Error (base/error.h).
# Usage: cmake -DROOT=<source dir> -P tests/no_assert.cmake
set(found "")
foreach(dir base importer graph kernels engine runtime include)
  file(GLOB_RECURSE sources "${ROOT}/${dir}/*.h" "${ROOT}/${dir}/*.hpp" "${ROOT}/${dir}/*.cpp" "${ROOT}/${dir}/*.c")
  foreach(source ${sources})
    file(STRINGS "${source}" lines REGEX "(^|[^_a-zA-Z0-9:])(assert|abort|exit|quick_exit|_Exit)[ ]*\\(|std::terminate")
    foreach(line ${lines})
      # Comments may name them.
      if(NOT line MATCHES "^[ ]*//")
        file(RELATIVE_PATH relative "${ROOT}" "${source}")
        string(APPEND found "  ${relative}: ${line}\n")
      endif()
    endforeach()
  endforeach()
endforeach()
if(found)
  message(FATAL_ERROR "assert / abort / exit / terminate in the engine's sources (throw wam::Error instead):\n${found}")
endif()
message(STATUS "no assert, abort, exit or terminate in the engine's sources")
