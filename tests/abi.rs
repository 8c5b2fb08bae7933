//! The C header and the Rust ABI types agree on every size and offset.

mod common;

use std::mem::{offset_of, size_of};
use wm_abi::ffi::*;

#[test]
fn header_layout_matches_rust() {
    let dir = tempfile::tempdir().unwrap();
    let out = common::run_c_program("tests/c/layout.c", dir.path());
    let rust = [
        ("wmrun_bytes size", size_of::<WmBytes>()),
        ("wmrun_sink size", size_of::<WmSink>()),
        ("wmrun_tensor size", size_of::<WmTensor>()),
        ("wmrun_tensor.shape", offset_of!(WmTensor, shape)),
        ("wmrun_tensor.data", offset_of!(WmTensor, data)),
        ("wmrun_tensor.numel", offset_of!(WmTensor, numel)),
        ("wmrun_named_tensor size", size_of::<WmNamedTensor>()),
        ("wmrun_named_tensor.tensor", offset_of!(WmNamedTensor, tensor)),
        ("wmrun_tensor_sink size", size_of::<WmTensorSink>()),
        ("wmrun_step_result size", size_of::<WmStepResult>()),
        ("wmrun_step_result.truncated", offset_of!(WmStepResult, truncated)),
        ("wmrun_env_vtable size", size_of::<WmEnvVTable>()),
        ("wmrun_env_vtable.destroy", offset_of!(WmEnvVTable, destroy)),
        ("wmrun_policy_vtable size", size_of::<WmPolicyVTable>()),
        ("wmrun_policy_vtable.destroy", offset_of!(WmPolicyVTable, destroy)),
        ("wmrun_policy_vtable.export_weights", offset_of!(WmPolicyVTable, export)),
        ("wmrun_world_model_vtable size", size_of::<WmWorldModelVTable>()),
        (
            "wmrun_world_model_vtable.destroy",
            offset_of!(WmWorldModelVTable, destroy),
        ),
        (
            "wmrun_world_model_vtable.evaluate",
            offset_of!(WmWorldModelVTable, evaluate),
        ),
        (
            "wmrun_world_model_vtable.export_weights",
            offset_of!(WmWorldModelVTable, export),
        ),
        ("wmrun_plugin_desc size", size_of::<WmPluginDesc>()),
        ("wmrun_plugin_desc.kind", offset_of!(WmPluginDesc, kind)),
        ("wmrun_plugin_desc.name", offset_of!(WmPluginDesc, name)),
        ("wmrun_plugin_desc.ctx", offset_of!(WmPluginDesc, ctx)),
        ("wmrun_plugin_desc.vtable", offset_of!(WmPluginDesc, vtable)),
        ("wmrun_library size", size_of::<WmLibrary>()),
        ("wmrun_library.num_plugins", offset_of!(WmLibrary, num_plugins)),
        (
            "wmrun_library.plugin_desc_size",
            offset_of!(WmLibrary, plugin_desc_size),
        ),
        ("wmrun_library.plugins", offset_of!(WmLibrary, plugins)),
    ];
    let c: std::collections::HashMap<String, usize> = out
        .lines()
        .filter_map(|l| l.rsplit_once(' ').map(|(k, v)| (k.to_string(), v.parse().unwrap())))
        .collect();
    for (k, v) in rust {
        assert_eq!(c.get(k), Some(&v), "{k}: C says {:?}, Rust says {v}", c.get(k));
    }
    assert_eq!(c.len(), rust.len());
    assert_eq!(
        wm_abi::C_HEADER.contains("#define WMRUN_ABI_VERSION 1u"),
        ABI_VERSION == 1
    );
}
