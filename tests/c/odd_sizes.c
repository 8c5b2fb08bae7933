/* Two plugins whose tables lie about their layout, which the host must refuse before reading
 * a pointer out of them: `half-pointer`'s env table says its struct_size is 12 bytes (half a
 * function pointer past the size field), and the library's descriptors are listed normally. */
#include "wmrun_plugin.h"
static int32_t create(const void *ctx, wmrun_bytes c, wmrun_bytes x, void **inst, const wmrun_sink *err) {
    (void)ctx; (void)c; (void)x; (void)err;
    *inst = (void *)1;
    return WMRUN_OK;
}
static void destroy(void *inst) { (void)inst; }
static const wmrun_env_vtable VT = {sizeof(size_t) + 4, 0, 0, 0, 0, 0, destroy};
static const wmrun_plugin_desc P[] = {{sizeof(wmrun_plugin_desc), WMRUN_KIND_ENV, "half-pointer", "0", "", 0, 0, create, &VT}};
static const wmrun_library LIBRARY = {WMRUN_ABI_VERSION, 1, sizeof(wmrun_plugin_desc), P};
WMRUN_PLUGIN_ENTRY { return &LIBRARY; }
