# `ctest` runs the same pytest suite as `make test` (with the project's .venv when it exists, since the
# pinned PyPI packages live there), on the source tree.
if(EXISTS ${PROJECT_SOURCE_DIR}/.venv/bin/python)
    set(AFAR_TEST_PYTHON ${PROJECT_SOURCE_DIR}/.venv/bin/python)
else()
    set(AFAR_TEST_PYTHON ${PYTHON_EXECUTABLE})
endif()
add_test(NAME afar_pytest
         COMMAND ${AFAR_TEST_PYTHON} -m pytest -q ${PROJECT_SOURCE_DIR}/tests
         WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties(afar_pytest PROPERTIES
    ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/python"
    TIMEOUT 3600)
