# A minimal project that uses an installed eswn_ops through find_package (see
# scripts/cmake_test.sh):
#   cmake -S csrc/tests/consumer -B build-consumer \
#     -DCMAKE_PREFIX_PATH="<eswn_ops install prefix>;<torch cmake prefix>"
cmake_minimum_required(VERSION 3.18)
project(eswn_ops_consumer LANGUAGES CXX)
find_package(eswn_ops 0.1 REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE eswn_ops::eswn_ops)
set_target_properties(consumer PROPERTIES CXX_STANDARD 20 CXX_STANDARD_REQUIRED ON)
enable_testing()
add_test(NAME consumer COMMAND consumer)
