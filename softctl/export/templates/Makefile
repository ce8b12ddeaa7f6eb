# softctl generated C controller: host build.
#   make                    libsoftctl.a, libsoftctl.so, loop_example, bench_step (double)
#   make PRECISION=single   the same in float
#   make CC=aarch64-linux-gnu-gcc CFLAGS_ARCH=   cross-compile (e.g. for a Raspberry Pi)
#   make CFLAGS_ARCH=       for any processor of the host's architecture (not only this one)
# A change of compiler, flags or precision since the last build rebuilds everything
# (build.flags records them), so `make` after `make PRECISION=single` is double again.
CC ?= cc
PRECISION ?= double
# this processor's own instructions, when the compiler can build for it (else none)
ifeq ($(origin CFLAGS_ARCH), undefined)
  CFLAGS_ARCH := $(shell printf 'void f(double *a, int n) { int i; for (i = 0; i < n; i++) a[i] *= 2.0; }\n' | \
    $(CC) -O3 -march=native -x c -c - -o /dev/null >/dev/null 2>&1 && echo -march=native)
endif
CFLAGS ?= -O3 -fno-math-errno -Wall -Wno-unused-function -Wno-unused-variable -Wno-unused-but-set-variable
ifeq ($(PRECISION),single)
  PREC = -DSOFTCTL_SINGLE -DDAQP_SINGLE_PRECISION -Dcasadi_real=float
else ifneq ($(PRECISION),double)
  $(error PRECISION=$(PRECISION): use double or single)
endif
INC = -I. -Idaqp/include
SRC = $(wildcard softctl_*.c) $(wildcard daqp/src/*.c)
OBJ = $(SRC:.c=.o)
DAQP_HDR = $(wildcard daqp/include/*.h)
HDR = $(wildcard *.h) $(DAQP_HDR)
BUILD = $(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) $(LDFLAGS)

all: libsoftctl.a libsoftctl.so loop_example bench_step

build.flags: FORCE
	@echo '$(BUILD)' | cmp -s - $@ || echo '$(BUILD)' > $@

softctl_%.o: softctl_%.c $(HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) -fPIC $(INC) -c $< -o $@

daqp/src/%.o: daqp/src/%.c $(DAQP_HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) -fPIC $(INC) -c $< -o $@

libsoftctl.a: $(OBJ)
	rm -f $@
	ar rcs $@ $^

libsoftctl.so: $(OBJ)
	$(CC) $(LDFLAGS) -shared -o $@ $^ -lm

loop_example: loop_example.c libsoftctl.a $(HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) $(INC) $< libsoftctl.a $(LDFLAGS) -lm -o $@

bench_step: bench_step.c libsoftctl.a $(HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) $(INC) $< libsoftctl.a $(LDFLAGS) -lm -o $@

clean:
	rm -f $(OBJ) libsoftctl.a libsoftctl.so loop_example bench_step build.flags

.PHONY: all clean FORCE
