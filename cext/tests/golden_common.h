/*
 * golden_common.h - what the golden-vector test programs share: the check counter, 64-byte
 * aligned buffers, a bounds-checked little-endian reader of the files that
 * tests/golden/make_golden.py and make_engine_golden.py write, and the model section both
 * formats carry (make_golden.py's docstring: from "arch" to "y_std").
 * Plain C99 + POSIX, no Python: the programs run under qemu-aarch64 as well as natively.
 */
#ifndef GOLDEN_COMMON_H
#define GOLDEN_COMMON_H

#include <stddef.h>
#include <stdint.h>

#include "cmp_rnn.h"

#define GOLDEN_MAX_FILE_BYTES (64L << 20) /* golden files are a few MB at most */
#define GOLDEN_MAX_FILTER 1000

/* ---- checks: one line each ("PASS ..." / "FAIL ..."), counted */
extern int golden_passed, golden_failed;
void check(int ok, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
/* The summary line the scripts look for ("N passed, N failed"); the exit status. */
int golden_summary(void);

/* 64-byte aligned, as the API wants; never NULL-sized (posix_memalign(0) may return NULL). */
void *aligned_alloc64(size_t bytes);

/* The whole file in a malloc'd buffer (NULL: unreadable, empty or too big). */
unsigned char *read_file(const char *path, size_t *size);

/* ---- reading: explicit little-endian decoding, so the host order never matters */
typedef struct {
    const unsigned char *p;
    size_t left;
    int bad; /* set on the first read past the end; later reads return zeros */
} reader;

const unsigned char *take(reader *r, size_t n);
uint32_t get_u32_at(const unsigned char *b);
uint64_t get_u64_at(const unsigned char *b);
float f32_at(const unsigned char *b);
double f64_at(const unsigned char *b);
uint32_t rd_u32(reader *r);
double rd_f64(reader *r);
/* n values into a new 64-byte aligned array (NULL and r->bad on failure) */
float *rd_f32s(reader *r, size_t n);
double *rd_f64s(reader *r, size_t n);

/* ---- the model section */
typedef struct {
    cmp_spec spec; /* its weight pointers point at the arrays below */
    int input_filter;
    float *W_in[CMP_MAX_LAYERS], *W_rec[CMP_MAX_LAYERS], *b[CMP_MAX_LAYERS];
    float *out_W, *out_b, *x_mean, *x_std, *y_mean, *y_std;
} golden_model;

/* Parse the model section into g (zeroed first by the caller); NULL or what is wrong. */
const char *golden_read_model(reader *r, golden_model *g);
void golden_model_free(golden_model *g);

#endif /* GOLDEN_COMMON_H */
