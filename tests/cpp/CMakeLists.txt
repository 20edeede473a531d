# Interop peer on the official OpenIGTLink C++ library; built by tests/test_service_cpp.py.
cmake_minimum_required(VERSION 3.13)
project(tiptrack_igtl_peer CXX)
find_package(OpenIGTLink REQUIRED)
include(${OpenIGTLink_USE_FILE})
add_executable(peer peer.cxx)
target_include_directories(peer PRIVATE ${OpenIGTLink_INCLUDE_DIRS})
target_link_directories(peer PRIVATE ${OpenIGTLink_LIBRARY_DIRS})
target_link_libraries(peer PRIVATE ${OpenIGTLink_LIBRARIES})
