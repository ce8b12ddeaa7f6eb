"""C source shared by the tests that check a generated step allocates nothing: an
interposer of malloc/calloc/realloc that counts their calls (``count``), to be pasted
at the top of a test harness before its ``main``."""

ALLOC_COUNTER = r'''
extern void *__libc_malloc(size_t); extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
static long count = 0;
void *malloc(size_t n) { count++; return __libc_malloc(n); }
void *calloc(size_t a, size_t b) { count++; return __libc_calloc(a, b); }
void *realloc(void *p, size_t n) { count++; return __libc_realloc(p, n); }
'''
