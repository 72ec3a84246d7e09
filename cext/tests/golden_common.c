/*
 * golden_common.c - see golden_common.h.
 */
#define _POSIX_C_SOURCE 200112L /* posix_memalign */

#include "golden_common.h"

#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

int golden_passed, golden_failed;

void check(int ok, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fputs(ok ? "PASS " : "FAIL ", stdout);
    vprintf(fmt, ap);
    fputc('\n', stdout);
    va_end(ap);
    if (ok)
        golden_passed++;
    else
        golden_failed++;
}

int golden_summary(void) {
    printf("%d passed, %d failed\n", golden_passed, golden_failed);
    return golden_failed ? 1 : 0;
}

void *aligned_alloc64(size_t bytes) {
    void *p = NULL;
    if (posix_memalign(&p, CMP_ALIGN_BYTES, bytes ? bytes : CMP_ALIGN_BYTES) != 0) return NULL;
    return p;
}

unsigned char *read_file(const char *path, size_t *size) {
    FILE *f = fopen(path, "rb");
    *size = 0;
    if (!f) return NULL;
    unsigned char *buf = NULL;
    long len = -1;
    if (fseek(f, 0, SEEK_END) == 0) len = ftell(f);
    if (len > 0 && len <= GOLDEN_MAX_FILE_BYTES && fseek(f, 0, SEEK_SET) == 0) {
        buf = malloc((size_t)len);
        if (buf && fread(buf, 1, (size_t)len, f) != (size_t)len) {
            free(buf);
            buf = NULL;
        }
    }
    fclose(f);
    *size = buf ? (size_t)len : 0;
    return buf;
}

const unsigned char *take(reader *r, size_t n) {
    if (r->bad || n > r->left) {
        r->bad = 1;
        return NULL;
    }
    const unsigned char *p = r->p;
    r->p += n;
    r->left -= n;
    return p;
}

uint32_t get_u32_at(const unsigned char *b) {
    return (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)b[3] << 24;
}

uint64_t get_u64_at(const unsigned char *b) {
    return (uint64_t)get_u32_at(b) | (uint64_t)get_u32_at(b + 4) << 32;
}

float f32_at(const unsigned char *b) {
    const uint32_t u = get_u32_at(b);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

double f64_at(const unsigned char *b) {
    const uint64_t u = get_u64_at(b);
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

uint32_t rd_u32(reader *r) {
    const unsigned char *b = take(r, 4);
    return b ? get_u32_at(b) : 0;
}

double rd_f64(reader *r) {
    const unsigned char *b = take(r, 8);
    return b ? f64_at(b) : 0.0;
}

float *rd_f32s(reader *r, size_t n) {
    const unsigned char *b = take(r, 4 * n);
    float *out = b ? aligned_alloc64(n * sizeof *out) : NULL;
    if (!out) {
        r->bad = 1;
        return NULL;
    }
    for (size_t i = 0; i < n; i++) out[i] = f32_at(b + 4 * i);
    return out;
}

double *rd_f64s(reader *r, size_t n) {
    const unsigned char *b = take(r, 8 * n);
    double *out = b ? aligned_alloc64(n * sizeof *out) : NULL;
    if (!out) {
        r->bad = 1;
        return NULL;
    }
    for (size_t i = 0; i < n; i++) out[i] = f64_at(b + 8 * i);
    return out;
}

const char *golden_read_model(reader *r, golden_model *g) {
    const uint32_t arch = rd_u32(r), n_hist = rd_u32(r), n_layers = rd_u32(r);
    if (arch > CMP_ARCH_NN) return "bad arch";
    if (n_hist < 1 || n_hist > CMP_MAX_HIST || n_layers < 1 || n_layers > CMP_MAX_LAYERS)
        return "bad n_hist or n_layers";
    cmp_spec *s = &g->spec;
    s->arch = (cmp_arch)arch;
    s->n_hist = (int)n_hist;
    s->n_layers = (int)n_layers;
    for (uint32_t l = 0; l < n_layers; l++) {
        const uint32_t n = rd_u32(r);
        if (n < 1 || n > CMP_MAX_WIDTH) return "bad layer width";
        s->hidden[l] = (int)n;
    }
    const uint32_t act = rd_u32(r), out_act = rd_u32(r), filter = rd_u32(r);
    if (act > CMP_ACT_SELU || out_act > CMP_ACT_SELU) return "bad activation";
    if (filter > GOLDEN_MAX_FILTER) return "bad input_filter";
    s->activation = (cmp_act)act;
    s->output_activation = (cmp_act)out_act;
    g->input_filter = (int)filter;

    const size_t G = arch == CMP_ARCH_LSTM ? 4 : 1;
    size_t n_in = arch == CMP_ARCH_NN ? 1 + (size_t)CMP_N_X * n_hist : CMP_N_IN;
    for (uint32_t l = 0; l < n_layers; l++) {
        const size_t n = (size_t)s->hidden[l];
        g->W_in[l] = rd_f32s(r, G * n * n_in);
        if (arch != CMP_ARCH_NN) g->W_rec[l] = rd_f32s(r, G * n * n);
        g->b[l] = rd_f32s(r, G * n);
        s->W_in[l] = g->W_in[l];
        s->W_rec[l] = g->W_rec[l];
        s->b[l] = g->b[l];
        n_in = n;
    }
    s->out_W = g->out_W = rd_f32s(r, CMP_N_OUT * n_in);
    s->out_b = g->out_b = rd_f32s(r, CMP_N_OUT);
    s->x_mean = g->x_mean = rd_f32s(r, CMP_N_IN);
    s->x_std = g->x_std = rd_f32s(r, CMP_N_IN);
    s->y_mean = g->y_mean = rd_f32s(r, CMP_N_OUT);
    s->y_std = g->y_std = rd_f32s(r, CMP_N_OUT);
    return r->bad ? "truncated in the model" : NULL;
}

void golden_model_free(golden_model *g) {
    for (int l = 0; l < CMP_MAX_LAYERS; l++) {
        free(g->W_in[l]);
        free(g->W_rec[l]);
        free(g->b[l]);
    }
    free(g->out_W);
    free(g->out_b);
    free(g->x_mean);
    free(g->x_std);
    free(g->y_mean);
    free(g->y_std);
    memset(g, 0, sizeof *g);
}
