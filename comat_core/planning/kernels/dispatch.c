/*
 * Runtime CPU dispatch of the native kernels. The library links token_step.c compiled once per CPU level
 * (kernels/build.py), its entry points named comat_<variant>_<name>; this file, compiled for the baseline of the
 * architecture, answers which of those levels the running CPU executes, so one library serves every machine of
 * an architecture and none runs an instruction its CPU lacks. The binding asks in its order of preference
 * (v4, v3, base) and calls the first variant that the CPU runs and the library holds.
 *
 *   x86-64-v4: AVX-512 F/BW/CD/DQ/VL on top of v3;  x86-64-v3: AVX2, FMA, BMI1/2, F16C;  base: the architecture's
 *   baseline (x86-64: SSE2; aarch64: NEON).
 */

#include <string.h>

#define COMAT_DISPATCH_VERSION 1

int comat_dispatch_version(void) { return COMAT_DISPATCH_VERSION; }

#ifndef COMAT_SOURCE_HASH
#define COMAT_SOURCE_HASH "unknown"
#endif
/* The hash of the sources and flags the library was built from (build.py's source_hash). */
const char *comat_source_hash(void) { return COMAT_SOURCE_HASH; }

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
static int runs_v3(void) {
    return __builtin_cpu_supports("avx") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
           __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2") && __builtin_cpu_supports("f16c");
}

static int runs_v4(void) {
    return runs_v3() && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
           __builtin_cpu_supports("avx512cd") && __builtin_cpu_supports("avx512dq") &&
           __builtin_cpu_supports("avx512vl");
}

/* 1 if this CPU (and its operating system, which must save the wider registers) runs `variant`. */
int comat_cpu_runs(const char *variant) {
    __builtin_cpu_init();
    if (strcmp(variant, "v4") == 0) return runs_v4();
    if (strcmp(variant, "v3") == 0) return runs_v3();
    return strcmp(variant, "base") == 0;
}
#else
int comat_cpu_runs(const char *variant) { return strcmp(variant, "base") == 0; }
#endif
