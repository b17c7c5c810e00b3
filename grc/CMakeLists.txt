# GRC block definitions go where gnuradio-companion looks for blocks under the install prefix;
# the example flowgraphs go to share/gnuradio/afar/examples.
file(GLOB _yml ${CMAKE_CURRENT_SOURCE_DIR}/*.block.yml ${CMAKE_CURRENT_SOURCE_DIR}/*.tree.yml)
install(FILES ${_yml} DESTINATION ${GRC_BLOCKS_DIR})
file(GLOB _grc ${CMAKE_CURRENT_SOURCE_DIR}/*.grc)
install(FILES ${_grc} DESTINATION ${GR_PKG_AFAR_DATA_DIR}/examples)
