//! The `linear` world model exported as a plugin library.
wm_abi::export_plugins!(wm_linear_wm::PLUGINS);
