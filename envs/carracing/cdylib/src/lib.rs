//! The `carracing` env exported as a plugin library, the same plugin the `wmrun` binary can link in.
wm_abi::export_plugins!(wm_env_carracing::PLUGINS);
