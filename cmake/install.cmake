# `cmake --install BUILD --prefix P`: the public headers (include/wam/), the static libraries wam_runtime links,
# the `wam` tool, and the CMake package lib/cmake/wam, so that a consumer writes find_package(wam REQUIRED) and
# target_link_libraries(app PRIVATE wam::wam) (docs/embedding.md; scripts/check-install tests it).
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

set(WAM_INSTALL_CMAKEDIR ${CMAKE_INSTALL_LIBDIR}/cmake/wam)

# The project's libraries wam_runtime links, directly or not, into `out`: all are installed and exported, so a
# library added under the runtime later is too (install(EXPORT) would otherwise fail to configure).
function(wam_link_closure target out)
  set(found ${${out}})
  get_target_property(direct ${target} LINK_LIBRARIES)
  get_target_property(interface ${target} INTERFACE_LINK_LIBRARIES)
  foreach(item IN LISTS direct interface)
    string(REGEX REPLACE "^\\$<LINK_ONLY:(.*)>$" "\\1" item "${item}")
    if(NOT TARGET "${item}")
      continue()
    endif()
    get_target_property(aliased ${item} ALIASED_TARGET)
    if(aliased)
      set(item ${aliased})
    endif()
    get_target_property(imported ${item} IMPORTED)
    if(NOT imported AND NOT item IN_LIST found)
      list(APPEND found ${item})
      wam_link_closure(${item} found)
    endif()
  endforeach()
  set(${out} ${found} PARENT_SCOPE)
endfunction()
set(wam_installed_libraries wam_runtime)
wam_link_closure(wam_runtime wam_installed_libraries)

# Exported as wam::base, wam::graph, ... with the runtime as wam::wam: linking it brings the rest.
foreach(library ${wam_installed_libraries})
  string(REGEX REPLACE "^wam_" "" export_name ${library})
  set_target_properties(${library} PROPERTIES EXPORT_NAME ${export_name})
endforeach()
set_target_properties(wam_runtime PROPERTIES EXPORT_NAME wam)
# In the tree the include paths come from the top-level include_directories(); installed, from here.
target_include_directories(wam_runtime INTERFACE $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_compile_features(wam_runtime INTERFACE cxx_std_20)  # wam/wam.hpp uses std::span

install(TARGETS ${wam_installed_libraries} EXPORT wamTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(TARGETS wam RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})  # synth / convert / inspect for embedders
# The public headers only: wam.hpp includes wam/error.h and the standard library, wam.h nothing but C headers.
install(FILES include/wam/wam.h include/wam/wam.hpp include/wam/error.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/wam)

install(EXPORT wamTargets NAMESPACE wam:: DESTINATION ${WAM_INSTALL_CMAKEDIR})
configure_package_config_file(cmake/wamConfig.cmake.in ${CMAKE_BINARY_DIR}/wamConfig.cmake INSTALL_DESTINATION ${WAM_INSTALL_CMAKEDIR})
# 0.x: a minor version may change the ABI, so only the same major.minor is compatible.
write_basic_package_version_file(${CMAKE_BINARY_DIR}/wamConfigVersion.cmake VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
# opencv.cmake: wam_runtime links the OpenCV imported targets it defines, so the consumer defines them again.
install(FILES ${CMAKE_BINARY_DIR}/wamConfig.cmake ${CMAKE_BINARY_DIR}/wamConfigVersion.cmake cmake/opencv.cmake
        DESTINATION ${WAM_INSTALL_CMAKEDIR})
