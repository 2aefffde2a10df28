# The web viewer in a real browser (Debian's chromium, headless, driven by puppeteer-core from the
# build tree's node_modules): the real semmapd with --http-listen, the demo street ingested over
# gRPC, viewer_test.mjs in the page. About 15 s; labelled slow so the sanitizer runs leave it out
# (the browser half is not instrumented). Skips when chromium, node or the packages are absent.
semmap_add_test(viewer_browser_test
  SOURCES viewer_browser_test.cpp
  LIBS semmap_mapstore semmap_convert semmap_proto nlohmann_json::nlohmann_json
  LABELS slow browser
  COSTS ViewerBrowserTest.DemoMapShowsClassColoursTogglesClassesAndAClickShowsTheLabel=20)
target_compile_definitions(viewer_browser_test PRIVATE SEMMAPD_PATH="$<TARGET_FILE:semmapd>")
add_dependencies(viewer_browser_test semmapd)
if(TARGET semmap_web)
  add_dependencies(viewer_browser_test semmap_web)
endif()
