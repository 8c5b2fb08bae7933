/* Prints the size and field offsets of every ABI struct, compared against Rust's by tests/abi.rs. */
#include <stdio.h>
#include <stddef.h>
#include "wmrun_plugin.h"
#define S(t) printf(#t " size %zu\n", sizeof(t))
#define O(t, f) printf(#t "." #f " %zu\n", offsetof(t, f))
int main(void) {
    S(wmrun_bytes); S(wmrun_sink); S(wmrun_tensor); O(wmrun_tensor, shape); O(wmrun_tensor, data); O(wmrun_tensor, numel);
    S(wmrun_named_tensor); O(wmrun_named_tensor, tensor); S(wmrun_tensor_sink); S(wmrun_step_result); O(wmrun_step_result, truncated);
    S(wmrun_env_vtable); O(wmrun_env_vtable, destroy); S(wmrun_policy_vtable); O(wmrun_policy_vtable, destroy);
    O(wmrun_policy_vtable, export_weights);
    S(wmrun_world_model_vtable); O(wmrun_world_model_vtable, destroy); O(wmrun_world_model_vtable, evaluate);
    O(wmrun_world_model_vtable, export_weights);
    S(wmrun_plugin_desc); O(wmrun_plugin_desc, kind); O(wmrun_plugin_desc, name); O(wmrun_plugin_desc, ctx); O(wmrun_plugin_desc, vtable);
    S(wmrun_library); O(wmrun_library, num_plugins); O(wmrun_library, plugin_desc_size); O(wmrun_library, plugins);
    return 0;
}
