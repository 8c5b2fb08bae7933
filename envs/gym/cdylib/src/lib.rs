//! The `gym:` env family exported as a plugin library, the same plugin the `wmrun` binary links in.
wm_abi::export_plugins!(wm_env_gym::PLUGINS);
