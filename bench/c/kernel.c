/* kernel.c: the in-process C scorer's per-frame time, for bench/c_side_by_side.rs, which times
 * the Rust kernel (Scorer::score) on the same frames and model in rounds interleaved with this.
 *
 *   kernel MODEL POOL BATCH WARMUP CALLS OUT
 *
 * POOL: little-endian f32 frames of BATCH x D logits, back to back; call i scores pool frame
 * i % (number of frames) with gmmdet_scorer_score (no labels, no per-class matrix, as the Rust
 * bench scores). The first WARMUP calls are not timed; OUT gets the CALLS times as
 * little-endian u64 nanoseconds (CLOCK_MONOTONIC around each call). */
#define _POSIX_C_SOURCE 200809L

#include <gmmdet/gmmdet.h>

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static uint64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * 1000000000u + (uint64_t)t.tv_nsec;
}

static int fail(const char *what, gmmdet_status st) {
    fprintf(stderr, "kernel: %s: %s: %s\n", what, gmmdet_status_name(st), gmmdet_last_error());
    return 1;
}

/* The whole file, and its size in floats. */
static float *read_pool(const char *path, size_t *floats) {
    FILE *f = fopen(path, "rb");
    float *buf = NULL;
    long size;
    if (!f)
        return NULL;
    if (fseek(f, 0, SEEK_END) == 0 && (size = ftell(f)) > 0 && fseek(f, 0, SEEK_SET) == 0) {
        buf = malloc((size_t)size);
        if (buf && fread(buf, 1, (size_t)size, f) != (size_t)size) {
            free(buf);
            buf = NULL;
        }
        *floats = (size_t)size / sizeof(float);
    }
    fclose(f);
    return buf;
}

static int write_ns(const char *path, const uint64_t *ns, size_t n) {
    FILE *f = fopen(path, "wb");
    size_t i;
    int k;
    if (!f)
        return 1;
    for (i = 0; i < n; i++) {
        unsigned char le[8];
        for (k = 0; k < 8; k++)
            le[k] = (unsigned char)(ns[i] >> (8 * k));
        fwrite(le, 1, sizeof le, f);
    }
    return fclose(f) != 0;
}

/* Times `calls` scores after `warmup` untimed ones; the buffers are the caller's. */
static gmmdet_status time_calls(gmmdet_scorer *s, const float *pool, size_t frames,
                                uint32_t batch, uint32_t d, size_t warmup, size_t calls,
                                gmmdet_verdict *records, uint64_t *ns) {
    size_t i;
    for (i = 0; i < warmup + calls; i++) {
        const float *x = pool + (i % frames) * batch * d;
        uint64_t t = now_ns();
        gmmdet_status st = gmmdet_scorer_score(s, x, batch, d, NULL, records, batch, NULL, 0);
        uint64_t dt = now_ns() - t;
        if (st != GMMDET_OK)
            return st;
        if (i >= warmup)
            ns[i - warmup] = dt;
    }
    return GMMDET_OK;
}

int main(int argc, char **argv) {
    gmmdet_scorer *s = NULL;
    gmmdet_model_info info;
    gmmdet_status st;
    size_t floats = 0, frames, warmup, calls;
    uint32_t batch;
    float *pool;
    gmmdet_verdict *records;
    uint64_t *ns;
    int rc;
    if (argc != 7) {
        fprintf(stderr, "usage: kernel MODEL POOL BATCH WARMUP CALLS OUT\n");
        return 2;
    }
    batch = (uint32_t)strtoul(argv[3], NULL, 10);
    warmup = strtoul(argv[4], NULL, 10);
    calls = strtoul(argv[5], NULL, 10);
    if ((st = gmmdet_scorer_open(argv[1], &s)) != GMMDET_OK)
        return fail(argv[1], st);
    gmmdet_scorer_info(s, &info);
    pool = read_pool(argv[2], &floats);
    frames = batch && info.logit_dim ? floats / ((size_t)batch * info.logit_dim) : 0;
    if (!pool || frames == 0 || floats % ((size_t)batch * info.logit_dim) != 0) {
        fprintf(stderr, "kernel: %s: not whole frames of %u x %u f32\n", argv[2], batch,
                info.logit_dim);
        return 1;
    }
    records = malloc(batch * sizeof *records);
    ns = malloc((calls ? calls : 1) * sizeof *ns);
    if (!records || !ns)
        return 1;
    st = time_calls(s, pool, frames, batch, info.logit_dim, warmup, calls, records, ns);
    rc = st != GMMDET_OK ? fail("gmmdet_scorer_score", st) : write_ns(argv[6], ns, calls);
    free(pool);
    free(records);
    free(ns);
    gmmdet_scorer_close(&s);
    return rc;
}
