# Installs the afar_blocks package (blocks, core, sim, apps code) into GNU Radio's Python directory.
foreach(sub . core sim apps)
    file(GLOB _py RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/${sub}/*.py)
    GR_PYTHON_INSTALL(FILES ${_py} DESTINATION ${GR_PYTHON_DIR}/afar_blocks/${sub})
endforeach()
file(GLOB _data RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/core/*.json)
if(_data)
    install(FILES ${_data} DESTINATION ${GR_PYTHON_DIR}/afar_blocks/core)
endif()
