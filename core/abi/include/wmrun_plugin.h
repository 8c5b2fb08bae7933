/*
 * wmrun_plugin.h -- the wmrun plugin ABI, version 1, for plugins written in C or C++.
 *
 * A plugin library is a shared object exporting one symbol,
 *
 *     const wmrun_library *wmrun_plugin_entry(void);
 *
 * which returns a static table of plugins (envs, policies, world models). The host checks
 * `abi_version` first and refuses any other version, naming both.
 *
 * Rules of the boundary (the same as for Rust plugins built with wm_abi::export_plugins!):
 *  - The host owns every buffer. Inputs are borrowed for the duration of one call. Outputs go
 *    into host memory: fixed-shape outputs (observations, frames) into a tensor the host
 *    passes, which the plugin must fill completely and must never read; variable outputs
 *    through a wmrun_tensor_sink (the host allocates, the plugin fills) or, for bytes such
 *    as JSON and error messages, a wmrun_sink.
 *  - Every function returns a status (WMRUN_OK or an error code) and may write a UTF-8
 *    message to its `err` sink. After WMRUN_ERR_PANIC the host only calls `destroy`.
 *  - Specs, configs and infos are UTF-8 JSON (see docs/PLUGINS.md for their schemas).
 *  - Every table starts with its own size in bytes (struct_size); a host reads only the
 *    fields it knows, so tables can grow in later versions.
 *  - An instance is used by one thread at a time but may move between threads.
 *  - Episode order (step after the end, before reset) is enforced by the host; an env
 *    only has to implement the transitions.
 */
#ifndef WMRUN_PLUGIN_H
#define WMRUN_PLUGIN_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define WMRUN_ABI_VERSION 1u

/* Status codes. */
#define WMRUN_OK 0
#define WMRUN_ERR 1               /* generic failure; the message says what happened */
#define WMRUN_ERR_PANIC 2         /* the plugin crashed in a way it caught; the instance is dead */
#define WMRUN_ERR_CONFIG 3        /* config rejected; message "key: reason" */
#define WMRUN_ERR_NEEDS_RESET 4   /* step without a running episode */
#define WMRUN_ERR_POISONED 5      /* the instance failed earlier and can only be destroyed */
#define WMRUN_ERR_UNSUPPORTED 6   /* the operation is not provided */
#define WMRUN_ERR_SHAPE 7         /* a tensor had the wrong shape or dtype */
#define WMRUN_ERR_INVALID_VALUE 8 /* NaN or an out-of-range value */
#define WMRUN_ERR_IO 9            /* a file could not be read or written */

/* Element types. */
#define WMRUN_DTYPE_U8 0u
#define WMRUN_DTYPE_F32 1u
#define WMRUN_DTYPE_I64 2u

/* Plugin kinds. */
#define WMRUN_KIND_ENV 1u
#define WMRUN_KIND_POLICY 2u
#define WMRUN_KIND_WORLD_MODEL 3u

/* Borrowed bytes; ptr may be NULL when len is 0. */
typedef struct wmrun_bytes {
    const uint8_t *ptr;
    size_t len;
} wmrun_bytes;

/* A host-owned byte sink: call write() (any number of times) to append bytes. */
typedef struct wmrun_sink {
    void *ctx;
    void (*write)(void *ctx, const uint8_t *data, size_t len);
} wmrun_sink;

/* A tensor: dtype, shape and contiguous row-major data; numel is the product of the shape. */
typedef struct wmrun_tensor {
    uint32_t dtype;
    uint32_t ndim;
    const size_t *shape;
    void *data;
    size_t numel;
} wmrun_tensor;

/* A named tensor, for batches. */
typedef struct wmrun_named_tensor {
    wmrun_bytes name;
    wmrun_tensor tensor;
} wmrun_named_tensor;

/* A host-owned tensor allocator: returns zeroed memory for a named output, or NULL. */
typedef struct wmrun_tensor_sink {
    void *ctx;
    void *(*alloc)(void *ctx, wmrun_bytes name, uint32_t dtype, uint32_t ndim, const size_t *shape);
} wmrun_tensor_sink;

/* Scalar results of an env step. */
typedef struct wmrun_step_result {
    double reward;
    uint8_t terminated;
    uint8_t truncated;
} wmrun_step_result;

/* Env functions. `inst` is what create() returned. render and close may be NULL. */
typedef struct wmrun_env_vtable {
    size_t struct_size; /* sizeof(wmrun_env_vtable) */
    /* Write the EnvSpec JSON to out. */
    int32_t (*spec)(void *inst, const wmrun_sink *out, const wmrun_sink *err);
    /* Start an episode (reseed when has_seed), fill obs, optionally write an info JSON object. */
    int32_t (*reset)(void *inst, uint8_t has_seed, uint64_t seed, wmrun_bytes options_json,
                     const wmrun_tensor *obs, const wmrun_sink *info, const wmrun_sink *err);
    /* Apply action, fill obs and result, optionally write an info JSON object. */
    int32_t (*step)(void *inst, const wmrun_tensor *action, const wmrun_tensor *obs,
                    wmrun_step_result *result, const wmrun_sink *info, const wmrun_sink *err);
    /* Fill an RGB u8 frame of shape [h, w, 3] (the spec's render_size). */
    int32_t (*render)(void *inst, const wmrun_tensor *frame, const wmrun_sink *err);
    /* Release resources; calling it twice must be fine. */
    int32_t (*close)(void *inst, const wmrun_sink *err);
    /* Free the instance; called exactly once. */
    void (*destroy)(void *inst);
} wmrun_env_vtable;

/* Policy functions. learn, save, load and export may be NULL. */
typedef struct wmrun_policy_vtable {
    size_t struct_size;
    int32_t (*spec)(void *inst, const wmrun_sink *out, const wmrun_sink *err);
    /* Allocate through out and fill: "actions" [B, A...], "log_probs" [B] f32, "values" [B] f32. */
    int32_t (*act)(void *inst, const wmrun_tensor *inputs, uint8_t deterministic, uint64_t seed,
                   const wmrun_tensor_sink *out, const wmrun_sink *err);
    /* Learn from a rollout (names in docs/PLUGINS.md); write a JSON object of numbers. */
    int32_t (*learn)(void *inst, const wmrun_named_tensor *batch, size_t n, const wmrun_sink *metrics,
                     const wmrun_sink *err);
    int32_t (*save)(void *inst, wmrun_bytes path, const wmrun_sink *err);
    int32_t (*load)(void *inst, wmrun_bytes path, const wmrun_sink *err);
    void (*destroy)(void *inst);
    /* A weights-only safetensors export for use outside wmrun (docs/EXPORT.md). Added after
       ABI 1 was first released: a table without it is shorter (struct_size says so). */
    int32_t (*export_weights)(void *inst, wmrun_bytes path, const wmrun_sink *err);
} wmrun_policy_vtable;

/* World-model functions. decode, sample, train, save, load, evaluate and export may be NULL. */
typedef struct wmrun_world_model_vtable {
    size_t struct_size;
    int32_t (*spec)(void *inst, const wmrun_sink *out, const wmrun_sink *err);
    /* "z" [B, L] */
    int32_t (*encode)(void *inst, const wmrun_tensor *obs, const wmrun_tensor_sink *out, const wmrun_sink *err);
    /* "obs" [B, O...] */
    int32_t (*decode)(void *inst, const wmrun_tensor *z, const wmrun_tensor_sink *out, const wmrun_sink *err);
    /* "state" [B, S] */
    int32_t (*initial_state)(void *inst, size_t batch, const wmrun_tensor_sink *out, const wmrun_sink *err);
    /* "state" [B,S], "weights" [B,K], "means" [B,K,L], "stds" [B,K,L], "reward" [B], "done" [B] */
    int32_t (*predict)(void *inst, const wmrun_tensor *state, const wmrun_tensor *z, const wmrun_tensor *action,
                       const wmrun_tensor_sink *out, const wmrun_sink *err);
    /* "features" [B, F] */
    int32_t (*features)(void *inst, const wmrun_tensor *z, const wmrun_tensor *state, const wmrun_tensor_sink *out,
                        const wmrun_sink *err);
    /* From a prediction's named tensors, "z" [B, L]. */
    int32_t (*sample)(void *inst, const wmrun_named_tensor *prediction, size_t n, float temperature, uint64_t seed,
                      const wmrun_tensor_sink *out, const wmrun_sink *err);
    int32_t (*train)(void *inst, const wmrun_named_tensor *batch, size_t n, const wmrun_sink *metrics,
                     const wmrun_sink *err);
    int32_t (*save)(void *inst, wmrun_bytes path, const wmrun_sink *err);
    int32_t (*load)(void *inst, wmrun_bytes path, const wmrun_sink *err);
    void (*destroy)(void *inst);
    /* Like train without updating anything: held-out metrics JSON (may be NULL). */
    int32_t (*evaluate)(void *inst, const wmrun_named_tensor *batch, size_t n, const wmrun_sink *metrics,
                        const wmrun_sink *err);
    /* A weights-only safetensors export (docs/EXPORT.md); may be NULL, and absent in older tables. */
    int32_t (*export_weights)(void *inst, wmrun_bytes path, const wmrun_sink *err);
} wmrun_world_model_vtable;

/* One plugin of a library. */
typedef struct wmrun_plugin_desc {
    size_t struct_size; /* sizeof(wmrun_plugin_desc) */
    uint32_t kind;      /* WMRUN_KIND_* */
    const char *name;   /* NUL-terminated UTF-8 */
    const char *version;
    const char *description;
    const void *ctx; /* passed back to resolve_config and create */
    /* Validate a JSON config and write it back with defaults (may be NULL). */
    int32_t (*resolve_config)(const void *ctx, wmrun_bytes config_json, const wmrun_sink *out, const wmrun_sink *err);
    /* Create an instance from a JSON config and a JSON context (spaces and seed for policies and
       world models, {} for envs). Store it in *instance. */
    int32_t (*create)(const void *ctx, wmrun_bytes config_json, wmrun_bytes context_json, void **instance,
                      const wmrun_sink *err);
    /* wmrun_env_vtable, wmrun_policy_vtable or wmrun_world_model_vtable, by kind. */
    const void *vtable;
} wmrun_plugin_desc;

/* What wmrun_plugin_entry returns. abi_version stays the first field in every version. */
typedef struct wmrun_library {
    uint32_t abi_version; /* WMRUN_ABI_VERSION */
    uint32_t num_plugins;
    size_t plugin_desc_size; /* sizeof(wmrun_plugin_desc): the stride of plugins */
    const wmrun_plugin_desc *plugins;
} wmrun_library;

#if defined(_WIN32)
#define WMRUN_EXPORT __declspec(dllexport)
#else
#define WMRUN_EXPORT __attribute__((visibility("default")))
#endif

/* Declare the entry point with this macro: WMRUN_PLUGIN_ENTRY { return &my_library; } */
#define WMRUN_PLUGIN_ENTRY WMRUN_EXPORT const wmrun_library *wmrun_plugin_entry(void)

/* Helper: write a NUL-terminated string to a sink (a NULL sink is ignored). */
static inline void wmrun_sink_puts(const wmrun_sink *sink, const char *s) {
    size_t n = 0;
    if (!sink || !sink->write || !s) return;
    while (s[n]) n++;
    sink->write(sink->ctx, (const uint8_t *)s, n);
}

#ifdef __cplusplus
}
#endif

#endif /* WMRUN_PLUGIN_H */
