cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

# Built two ways: (1) colcon / plain CMake in a regular ROS 2 Jazzy install; (2) `pip install ./interfaces/tf2_msgs`
# (scikit-build-core, see pyproject.toml) against the ROS 2 Jazzy wheels from PyPI.
if(DEFINED SKBUILD)
  # The build wheels (ament_cmake, rosidl generators) live in pip's isolated build environment:
  # find their prefix from ament_cmake_core's location (<prefix>/lib/python3.X/site-packages/ament_cmake_core).
  find_package(Python3 REQUIRED COMPONENTS Interpreter)
  execute_process(
    COMMAND "${Python3_EXECUTABLE}" -c
      "import ament_cmake_core, os; print(os.path.abspath(os.path.join(list(ament_cmake_core.__path__)[0], '..', '..', '..', '..')))"
    OUTPUT_VARIABLE _BUILD_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE _rc)
  if(NOT _rc EQUAL 0)
    message(FATAL_ERROR "tf2_msgs: cannot locate the ament_cmake_core build wheel (ros-jazzy-ament-cmake)")
  endif()
  # The runtime prefix (the venv being installed into) also holds wheels (std_msgs, rclpy...).
  set(_prefixes "${_BUILD_PREFIX}")
  if(DEFINED ENV{VIRTUAL_ENV})
    list(APPEND _prefixes "$ENV{VIRTUAL_ENV}")
  endif()
  list(APPEND _prefixes "${CMAKE_INSTALL_PREFIX}")
  list(PREPEND CMAKE_PREFIX_PATH ${_prefixes})
  string(REPLACE ";" ":" _ament "${_prefixes}")
  if(DEFINED ENV{AMENT_PREFIX_PATH})
    set(ENV{AMENT_PREFIX_PATH} "${_ament}:$ENV{AMENT_PREFIX_PATH}")
  else()
    set(ENV{AMENT_PREFIX_PATH} "${_ament}")
  endif()
  message(STATUS "tf2_msgs: ROS wheel prefixes ${_ament}")
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

# The wheels' exported *__rosidl_generator_py targets carry the include path of the machine they were built
# on (/opt/python/cp3XX-.../include/python3.X). Replace it with this machine's Python and NumPy headers.
find_package(Python3 COMPONENTS Interpreter Development NumPy)
macro(_fix_imported_python_includes)
  get_property(_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_t IN LISTS _targets)
    get_target_property(_inc ${_t} INTERFACE_INCLUDE_DIRECTORIES)
    if(_inc AND "${_inc}" MATCHES "/opt/python/cp3")
      set(_new "")
      foreach(_d IN LISTS _inc)
        if(NOT _d MATCHES "^/opt/python/cp3")
          list(APPEND _new "${_d}")
        endif()
      endforeach()
      list(APPEND _new ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
      set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_new}")
    endif()
  endforeach()
endmacro()
_fix_imported_python_includes()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)
_fix_imported_python_includes()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
