# Installs the afar_blocks package (blocks, core, sim, apps code) into GNU Radio's Python directory,
# with the package's data files (the twin's calibrated channel, for one).
foreach(sub . core sim sim/channels apps)
    file(GLOB _py RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/${sub}/*.py)
    GR_PYTHON_INSTALL(FILES ${_py} DESTINATION ${GR_PYTHON_DIR}/afar_blocks/${sub})
    file(GLOB _data RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/${sub}/*.json
         ${CMAKE_CURRENT_SOURCE_DIR}/${sub}/*.npz)
    if(_data)
        install(FILES ${_data} DESTINATION ${GR_PYTHON_DIR}/afar_blocks/${sub})
    endif()
endforeach()
