# The C and C++ examples, built against an installed gmmdet package:
#   scripts/install-c --prefix DIR
#   cmake -S examples -B build -DCMAKE_PREFIX_PATH=DIR && cmake --build build
# detector and subscriber use the C++17 wrapper (gmmdet.hpp), plain_c the C ABI alone; all link
# the shared library (gmmdet::gmmdet), plain_c_static the same program against the static one.
cmake_minimum_required(VERSION 3.16)
project(gmmdet_examples LANGUAGES C CXX)

find_package(gmmdet 1.0 REQUIRED)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

# The project's bar for C and C++: no warning passes.
option(GMMDET_EXAMPLES_WERROR "Treat warnings as errors" ON)
set(gmmdet_warnings -Wall -Wextra -pedantic -Wshadow -Wconversion -Wsign-conversion)
if(GMMDET_EXAMPLES_WERROR)
  list(APPEND gmmdet_warnings -Werror)
endif()

add_executable(detector cxx/detector.cpp)
target_link_libraries(detector PRIVATE gmmdet::gmmdet)

add_executable(subscriber cxx/subscriber.cpp)
target_link_libraries(subscriber PRIVATE gmmdet::gmmdet)

add_executable(plain_c c/plain_c.c)
target_link_libraries(plain_c PRIVATE gmmdet::gmmdet m)

add_executable(plain_c_static c/plain_c.c)
target_link_libraries(plain_c_static PRIVATE gmmdet::gmmdet_static m)

foreach(example detector subscriber plain_c plain_c_static)
  target_compile_options(${example} PRIVATE ${gmmdet_warnings})
endforeach()
