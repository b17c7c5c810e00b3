# The pinned PyPI packages of requirements.txt (pymavlink, fastcrc, sigmf, defusedxml) for the interpreter that
# gnuradio-companion, grcc, the generated scripts and the installed apps run with (${PYTHON_EXECUTABLE}, i.e.
# /usr/bin/python3). Debian ships none of them at these versions, and a plain `pip install` would either refuse
# (PEP 668) or replace Debian's numpy, which breaks GNU Radio's bindings. So, at build time, with --no-deps:
#   1. the wheels: `pip wheel` from PyPI into <build>/wheelhouse, or taken from -DAFAR_WHEELHOUSE=DIR (offline);
#   2. unpacked into <build>/pydeps (`pip install --target`), which ctest puts on PYTHONPATH;
# and `cmake --install` copies <build>/pydeps next to afar_blocks in <prefix>/<GR_PYTHON_DIR>, so one PYTHONPATH
# (or none, for /usr/local) serves the package and its dependencies. -DAFAR_BUNDLE_PYDEPS=OFF leaves them out
# (a packager who provides them otherwise).
option(AFAR_BUNDLE_PYDEPS "install the pinned PyPI packages of requirements.txt next to afar_blocks" ON)
set(AFAR_WHEELHOUSE "" CACHE PATH
    "folder holding the wheels of requirements.txt (no network); empty: pip fetches them from PyPI at build time")
set(AFAR_PYDEPS_DIR "")
if(AFAR_BUNDLE_PYDEPS)
    set(_req ${PROJECT_SOURCE_DIR}/requirements.txt)
    set(AFAR_PYDEPS_DIR ${PROJECT_BINARY_DIR}/pydeps)
    set(_stamp ${PROJECT_BINARY_DIR}/pydeps.stamp)
    set(_pip ${PYTHON_EXECUTABLE} -m pip --disable-pip-version-check)
    if(AFAR_WHEELHOUSE)
        get_filename_component(AFAR_WHEELHOUSE_USED ${AFAR_WHEELHOUSE} ABSOLUTE)
        set(_fetch "")
    else()
        set(AFAR_WHEELHOUSE_USED ${PROJECT_BINARY_DIR}/wheelhouse)
        set(_fetch COMMAND ${_pip} wheel -q --no-deps --no-build-isolation -w ${AFAR_WHEELHOUSE_USED} -r ${_req})
    endif()
    add_custom_command(OUTPUT ${_stamp}
        COMMAND ${CMAKE_COMMAND} -E rm -rf ${AFAR_PYDEPS_DIR}
        ${_fetch}
        COMMAND ${_pip} install -q --no-deps --no-index --find-links ${AFAR_WHEELHOUSE_USED}
                --target ${AFAR_PYDEPS_DIR} -r ${_req}
        COMMAND ${CMAKE_COMMAND} -E touch ${_stamp}
        DEPENDS ${_req}
        COMMENT "gr-afar: pinned PyPI packages of requirements.txt (--no-deps) -> ${AFAR_PYDEPS_DIR}"
        VERBATIM)
    add_custom_target(afar_pydeps ALL DEPENDS ${_stamp})
    # their console scripts (pymavlink's mav*.py) stay out of <prefix>/bin
    install(DIRECTORY ${AFAR_PYDEPS_DIR}/ DESTINATION ${GR_PYTHON_DIR} PATTERN "bin" EXCLUDE)
    message(STATUS "gr-afar: PyPI deps     -> ${CMAKE_INSTALL_PREFIX}/${GR_PYTHON_DIR} (wheels: ${AFAR_WHEELHOUSE_USED})")
endif()
