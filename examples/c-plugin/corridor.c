/*
 * corridor: a wmrun env plugin written in plain C, to show (and test) that the ABI is C.
 *
 * A walker on a corridor of cells 0..length-1 starts on a seeded random cell in the left
 * half and must reach the last cell. Observation: f32 [2] = (position / (length-1), steps
 * left / max_steps). Action: Discrete(2), 0 = left, 1 = right. Reward: -0.01 per step and
 * +1 on reaching the end (terminated); truncated after max_steps. Deterministic.
 *
 * Build: cc -shared -fPIC -O2 -I ../../core/abi/include corridor.c -o libcorridor.so
 * Use:   wmrun --plugin ./libcorridor.so check corridor
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "wmrun_plugin.h"

typedef struct corridor {
    uint64_t rng;
    int64_t length, max_steps, pos, steps;
    int closed;
} corridor;

/* splitmix64: a seeded generator the caller controls through reset(seed). */
static uint64_t next_u64(uint64_t *s) {
    uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

/* Reads an integer field `"key": N` from a flat JSON object; returns def when absent. */
static int json_int(wmrun_bytes j, const char *key, int64_t def, int64_t *out) {
    char buf[512], pat[64];
    size_t n = j.len < sizeof buf - 1 ? j.len : sizeof buf - 1;
    *out = def;
    if (!j.ptr || n == 0) return 0;
    memcpy(buf, j.ptr, n);
    buf[n] = 0;
    snprintf(pat, sizeof pat, "\"%s\"", key);
    char *p = strstr(buf, pat);
    if (!p) return 0;
    p = strchr(p + strlen(pat), ':');
    if (!p) return -1;
    char *end;
    long long v = strtoll(p + 1, &end, 10);
    if (end == p + 1) return -1;
    *out = v;
    return 0;
}

static void observe(const corridor *c, const wmrun_tensor *obs) {
    float *o = (float *)obs->data;
    o[0] = (float)c->pos / (float)(c->length - 1);
    o[1] = (float)(c->max_steps - c->steps) / (float)c->max_steps;
}

static int32_t check_obs(const wmrun_tensor *obs, const wmrun_sink *err) {
    if (!obs || obs->dtype != WMRUN_DTYPE_F32 || obs->numel != 2) {
        wmrun_sink_puts(err, "corridor observations are f32 [2]");
        return WMRUN_ERR_SHAPE;
    }
    return WMRUN_OK;
}

static int32_t c_spec(void *inst, const wmrun_sink *out, const wmrun_sink *err) {
    corridor *c = inst;
    char buf[512];
    (void)err;
    snprintf(buf, sizeof buf,
             "{\"id\":\"corridor\",\"observation_space\":{\"type\":\"box\",\"shape\":[2],\"dtype\":\"f32\",\"low\":0.0,"
             "\"high\":1.0},\"action_space\":{\"type\":\"discrete\",\"n\":2},\"render_size\":[8,%lld],"
             "\"max_episode_steps\":%lld,\"deterministic\":true}",
             (long long)c->length * 4, (long long)c->max_steps);
    wmrun_sink_puts(out, buf);
    return WMRUN_OK;
}

static int32_t c_reset(void *inst, uint8_t has_seed, uint64_t seed, wmrun_bytes options, const wmrun_tensor *obs,
                       const wmrun_sink *info, const wmrun_sink *err) {
    corridor *c = inst;
    (void)options;
    (void)info;
    int32_t s = check_obs(obs, err);
    if (s != WMRUN_OK) return s;
    if (has_seed) c->rng = seed;
    c->pos = (int64_t)(next_u64(&c->rng) % (uint64_t)(c->length / 2));
    c->steps = 0;
    observe(c, obs);
    return WMRUN_OK;
}

static int32_t c_step(void *inst, const wmrun_tensor *action, const wmrun_tensor *obs, wmrun_step_result *result,
                      const wmrun_sink *info, const wmrun_sink *err) {
    corridor *c = inst;
    (void)info;
    int32_t s = check_obs(obs, err);
    if (s != WMRUN_OK) return s;
    if (!action || action->dtype != WMRUN_DTYPE_I64 || action->numel != 1) {
        wmrun_sink_puts(err, "corridor actions are i64 scalars (Discrete(2))");
        return WMRUN_ERR_SHAPE;
    }
    int64_t a = *(const int64_t *)action->data;
    if (a != 0 && a != 1) {
        wmrun_sink_puts(err, "corridor action must be 0 (left) or 1 (right)");
        return WMRUN_ERR_INVALID_VALUE;
    }
    c->pos += a == 1 ? 1 : -1;
    if (c->pos < 0) c->pos = 0;
    c->steps += 1;
    result->terminated = c->pos == c->length - 1;
    result->truncated = !result->terminated && c->steps >= c->max_steps;
    result->reward = -0.01 + (result->terminated ? 1.0 : 0.0);
    observe(c, obs);
    return WMRUN_OK;
}

static int32_t c_render(void *inst, const wmrun_tensor *frame, const wmrun_sink *err) {
    corridor *c = inst;
    size_t w = (size_t)c->length * 4;
    if (!frame || frame->dtype != WMRUN_DTYPE_U8 || frame->numel != 8 * w * 3) {
        wmrun_sink_puts(err, "render frame must be u8 [8, 4*length, 3]");
        return WMRUN_ERR_SHAPE;
    }
    uint8_t *px = frame->data;
    for (size_t y = 0; y < 8; y++)
        for (size_t x = 0; x < w; x++) {
            uint8_t *p = px + (y * w + x) * 3;
            size_t cell = x / 4;
            int walker = (int64_t)cell == c->pos, goal = (int64_t)cell == c->length - 1;
            p[0] = walker ? 220 : 40;
            p[1] = goal ? 200 : 40;
            p[2] = 50;
        }
    return WMRUN_OK;
}

static int32_t c_close(void *inst, const wmrun_sink *err) {
    (void)err;
    ((corridor *)inst)->closed = 1;
    return WMRUN_OK;
}

static void c_destroy(void *inst) { free(inst); }

static const wmrun_env_vtable VTABLE = {
    sizeof(wmrun_env_vtable), c_spec, c_reset, c_step, c_render, c_close, c_destroy,
};

static int32_t c_resolve(const void *ctx, wmrun_bytes config, const wmrun_sink *out, const wmrun_sink *err) {
    int64_t length, max_steps;
    char buf[128];
    (void)ctx;
    if (json_int(config, "length", 10, &length) || json_int(config, "max_steps", 50, &max_steps)) {
        wmrun_sink_puts(err, "length: expected an integer");
        return WMRUN_ERR_CONFIG;
    }
    if (length < 2 || length > 1000) {
        wmrun_sink_puts(err, "length: must be within 2..=1000");
        return WMRUN_ERR_CONFIG;
    }
    if (max_steps < 1) {
        wmrun_sink_puts(err, "max_steps: must be at least 1");
        return WMRUN_ERR_CONFIG;
    }
    snprintf(buf, sizeof buf, "{\"length\":%lld,\"max_steps\":%lld}", (long long)length, (long long)max_steps);
    wmrun_sink_puts(out, buf);
    return WMRUN_OK;
}

static int32_t c_create(const void *ctx, wmrun_bytes config, wmrun_bytes context, void **instance,
                        const wmrun_sink *err) {
    (void)context;
    int32_t s = c_resolve(ctx, config, NULL, err);
    if (s != WMRUN_OK) return s;
    corridor *c = calloc(1, sizeof *c);
    if (!c) {
        wmrun_sink_puts(err, "out of memory");
        return WMRUN_ERR;
    }
    json_int(config, "length", 10, &c->length);
    json_int(config, "max_steps", 50, &c->max_steps);
    c->rng = 0;
    *instance = c;
    return WMRUN_OK;
}

static const wmrun_plugin_desc PLUGINS[] = {{
    sizeof(wmrun_plugin_desc), WMRUN_KIND_ENV, "corridor", "0.1.0", "walk right along a corridor (a C plugin)", NULL,
    c_resolve, c_create, &VTABLE,
}};

static const wmrun_library LIBRARY = {WMRUN_ABI_VERSION, 1, sizeof(wmrun_plugin_desc), PLUGINS};

WMRUN_PLUGIN_ENTRY { return &LIBRARY; }
