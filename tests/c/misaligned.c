/* A library whose descriptor stride is not a multiple of the descriptor's alignment: the
 * second descriptor would be read from a misaligned address. The host must refuse it. */
#include "wmrun_plugin.h"
static int32_t create(const void *ctx, wmrun_bytes c, wmrun_bytes x, void **inst, const wmrun_sink *err) {
    (void)ctx; (void)c; (void)x; (void)err;
    *inst = (void *)1;
    return WMRUN_OK;
}
static void destroy(void *inst) { (void)inst; }
static const wmrun_env_vtable VT = {sizeof(wmrun_env_vtable), 0, 0, 0, 0, 0, destroy};
static const wmrun_plugin_desc P[] = {
    {sizeof(wmrun_plugin_desc), WMRUN_KIND_ENV, "first", "0", "", 0, 0, create, &VT},
    {sizeof(wmrun_plugin_desc), WMRUN_KIND_ENV, "second", "0", "", 0, 0, create, &VT},
};
static const wmrun_library LIBRARY = {WMRUN_ABI_VERSION, 2, sizeof(wmrun_plugin_desc) + 1, P};
WMRUN_PLUGIN_ENTRY { return &LIBRARY; }
