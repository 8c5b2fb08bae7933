//! wmrun app
