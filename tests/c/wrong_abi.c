/* A plugin built for a future ABI version: the host must refuse it, naming both versions. */
#include "wmrun_plugin.h"
static const wmrun_library LIBRARY = {99u, 0, sizeof(wmrun_plugin_desc), 0};
WMRUN_PLUGIN_ENTRY { return &LIBRARY; }
