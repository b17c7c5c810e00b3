# `ctest` runs the same pytest suite as `make test`, on the source tree: with the project's .venv when it exists
# (scripts/setup.sh), else with the system interpreter, the build's pydeps (the pinned PyPI packages, see
# cmake/AfarPyDeps.cmake) on its path. The install test builds its own prefix from the same wheels (no network).
if(EXISTS ${PROJECT_SOURCE_DIR}/.venv/bin/python)
    set(AFAR_TEST_PYTHON ${PROJECT_SOURCE_DIR}/.venv/bin/python)
else()
    set(AFAR_TEST_PYTHON ${PYTHON_EXECUTABLE})
endif()
set(_pypath ${PROJECT_SOURCE_DIR}/python)
set(_env "")
if(AFAR_PYDEPS_DIR)
    set(_pypath "${_pypath}:${AFAR_PYDEPS_DIR}")
    list(APPEND _env "AFAR_WHEELHOUSE=${AFAR_WHEELHOUSE_USED}")
endif()
list(APPEND _env "PYTHONPATH=${_pypath}")
add_test(NAME afar_pytest
         COMMAND ${AFAR_TEST_PYTHON} -m pytest -q ${PROJECT_SOURCE_DIR}/tests
         WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties(afar_pytest PROPERTIES ENVIRONMENT "${_env}" TIMEOUT 3600)
