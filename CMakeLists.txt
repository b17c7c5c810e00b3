# gr-afar: GNU Radio 3.10 out-of-tree package (Python blocks, GRC blocks, apps).
#   cmake -B build && cmake --build build && cmake --install build     (then: ctest --test-dir build)
cmake_minimum_required(VERSION 3.16)
project(gr-afar VERSION 0.1.0 LANGUAGES CXX)

# GNU Radio from Debian works only with the system interpreter; do not pick up another python3 on PATH.
if(NOT PYTHON_EXECUTABLE AND EXISTS /usr/bin/python3)
    set(PYTHON_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "python interpreter")
endif()

list(INSERT CMAKE_MODULE_PATH 0 ${PROJECT_SOURCE_DIR}/cmake/Modules)
find_package(Gnuradio "3.10" REQUIRED)   # Python-only package: the runtime is all we link against
include(GrPlatform)   # GR_PKG_DATA_DIR, LIB_SUFFIX
include(GrPython)     # GR_PYTHON_INSTALL, GR_PYTHON_DIR
include(GrMiscUtils)

set(GR_PKG_AFAR_DATA_DIR ${GR_PKG_DATA_DIR}/afar)
set(GRC_BLOCKS_DIR ${GR_PKG_DATA_DIR}/grc/blocks)
message(STATUS "gr-afar: Python package -> ${CMAKE_INSTALL_PREFIX}/${GR_PYTHON_DIR}/afar_blocks")
message(STATUS "gr-afar: GRC blocks     -> ${CMAKE_INSTALL_PREFIX}/${GRC_BLOCKS_DIR}")
include(${PROJECT_SOURCE_DIR}/cmake/AfarPyDeps.cmake)

enable_testing()

add_subdirectory(python/afar_blocks)
add_subdirectory(grc)
add_subdirectory(apps)
add_subdirectory(tests)
