# Repair the Python include directories that the ROS 2 wheels from PyPI hard-code.
#
# The wheels' exported CMake targets (e.g. std_msgs::std_msgs__rosidl_generator_py) carry the include
# directories of the machine that built them: /opt/python/cp3XX-cp3XX/include/python3.XX and
# .../site-packages/numpy/_core/include. Those do not exist here, so the generated C extension of an
# interface package fails to configure or compile. Setting Python3_INCLUDE_DIR does not change
# imported targets, and editing the installed export files would touch other packages.
#
# Use: cmake ... -DCMAKE_PROJECT_INCLUDE=<repo>/cmake/fix_python_include.cmake
# CMake includes this file right after the project() call. It defers, to the end of the top-level
# directory, one pass over that directory's imported targets: every INTERFACE_(SYSTEM_)INCLUDE_DIRECTORIES
# entry that does not exist and looks like a Python or NumPy include directory is replaced by this
# machine's Python3_INCLUDE_DIRS / Python3_NumPy_INCLUDE_DIRS. Entries that exist are left alone, so
# on a real ROS 2 install (or with correct wheels) nothing changes.

if(CMAKE_VERSION VERSION_LESS 3.21)
  message(WARNING "fix_python_include.cmake needs CMake >= 3.21 (cmake_language(DEFER)); not applied")
  return()
endif()

# Only once per configure, and only in the top-level project.
if(DEFINED HEV_EMS_FIX_PYTHON_INCLUDE_SCHEDULED)
  return()
endif()
set(HEV_EMS_FIX_PYTHON_INCLUDE_SCHEDULED TRUE)

function(hev_ems_fix_python_include_dirs)
  if(NOT Python3_INCLUDE_DIRS OR NOT Python3_NumPy_INCLUDE_DIRS)
    find_package(Python3 QUIET COMPONENTS Interpreter Development NumPy)
  endif()
  if(NOT Python3_INCLUDE_DIRS)
    message(WARNING "fix_python_include.cmake: Python3 development headers not found; nothing fixed")
    return()
  endif()
  get_property(targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  set(fixed 0)
  foreach(target IN LISTS targets)
    foreach(prop INTERFACE_INCLUDE_DIRECTORIES INTERFACE_SYSTEM_INCLUDE_DIRECTORIES)
      get_target_property(dirs ${target} ${prop})
      if(NOT dirs)
        continue()
      endif()
      set(new_dirs "")
      set(changed FALSE)
      foreach(dir IN LISTS dirs)
        if(NOT dir MATCHES "\\$<" AND NOT EXISTS "${dir}")
          if(dir MATCHES "numpy/(_core/)?include$")
            if(Python3_NumPy_INCLUDE_DIRS)
              list(APPEND new_dirs ${Python3_NumPy_INCLUDE_DIRS})
              set(changed TRUE)
              continue()
            endif()
          elseif(dir MATCHES "/include/python3\\.[0-9]+[a-z]*$")
            list(APPEND new_dirs ${Python3_INCLUDE_DIRS})
            set(changed TRUE)
            continue()
          endif()
        endif()
        list(APPEND new_dirs "${dir}")
      endforeach()
      if(changed)
        list(REMOVE_DUPLICATES new_dirs)
        set_property(TARGET ${target} PROPERTY ${prop} "${new_dirs}")
        math(EXPR fixed "${fixed} + 1")
      endif()
    endforeach()
  endforeach()
  if(fixed GREATER 0)
    message(STATUS "fix_python_include.cmake: replaced missing Python/NumPy include dirs in ${fixed} imported target properties")
  endif()
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL hev_ems_fix_python_include_dirs)
