# softctl generated C controller: host build.
#   make                    libsoftctl.a, libsoftctl.so, loop_example, bench_step (double)
#   make PRECISION=single   the same in float
#   make CC=aarch64-linux-gnu-gcc CFLAGS_ARCH=   cross-compile (e.g. for a Raspberry Pi)
#   make CFLAGS_ARCH=       for any processor of the host's architecture (not only this one)
# Symbols: the libraries export the softctl_* names only, so an application may link another
# DAQP beside them. libsoftctl.so is linked with the version script softctl.map (SO_EXPORTS,
# when the linker takes one: GNU ld, gold, lld); vendored DAQP's functions (setup_daqp,
# daqp_solve, ...) are local to it. libsoftctl.a is the objects linked into one (cc -r) in
# which every other global is made local ($(OBJCOPY) --keep-global-symbol='softctl_*'; set
# OBJCOPY=aarch64-linux-gnu-objcopy when cross-compiling). Where either cannot be done the
# make output says so, and that library carries DAQP's names, which then clash with (or are
# taken by) another DAQP linked beside it: link the other library then. The objects are
# compiled as before (no -fvisibility), so the step computes exactly what it did.
# A change of compiler, flags or precision since the last build rebuilds everything
# (build.flags records them), so `make` after `make PRECISION=single` is double again.
CC ?= cc
PRECISION ?= double
OBJCOPY ?= objcopy
# this processor's own instructions, when the compiler can build for it (else none)
ifeq ($(origin CFLAGS_ARCH), undefined)
  CFLAGS_ARCH := $(shell printf 'void f(double *a, int n) { int i; for (i = 0; i < n; i++) a[i] *= 2.0; }\n' | \
    $(CC) -O3 -march=native -x c -c - -o /dev/null >/dev/null 2>&1 && echo -march=native)
endif
# the shared library's exports, when the linker takes a version script (else none)
ifeq ($(origin SO_EXPORTS), undefined)
  SO_EXPORTS := $(shell printf 'int softctl_probe(void) { return 0; }\n' | $(CC) -shared -fPIC -x c - \
    -o .softctl_probe.so -Wl,--version-script=softctl.map >/dev/null 2>&1 && \
    echo -Wl,--version-script=softctl.map; rm -f .softctl_probe.so)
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
	rm -f $@ libsoftctl.o
	@if $(CC) -r -nostdlib -o libsoftctl.o $^ && \
	    $(OBJCOPY) --wildcard --keep-global-symbol='softctl_*' libsoftctl.o; then \
	  echo "ar rcs $@ libsoftctl.o   # one object: softctl_* global, DAQP's symbols local"; \
	  ar rcs $@ libsoftctl.o; \
	else \
	  echo "note: could not make DAQP's symbols local ($(CC) -r, $(OBJCOPY)): $@ is the plain archive," \
	       "whose DAQP names clash with another DAQP linked beside it (link libsoftctl.so then)"; \
	  rm -f libsoftctl.o; ar rcs $@ $^; \
	fi

libsoftctl.so: $(OBJ) softctl.map
	@test -n "$(SO_EXPORTS)" || echo "note: $(CC) takes no version script: $@ exports DAQP's names too" \
	  "(link libsoftctl.a beside another DAQP then)"
	$(CC) $(LDFLAGS) -shared -o $@ $(OBJ) $(SO_EXPORTS) -lm

loop_example: loop_example.c libsoftctl.a $(HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) $(INC) $< libsoftctl.a $(LDFLAGS) -lm -o $@

bench_step: bench_step.c libsoftctl.a $(HDR) build.flags
	$(CC) $(CFLAGS) $(CFLAGS_ARCH) $(PREC) $(INC) $< libsoftctl.a $(LDFLAGS) -lm -o $@

clean:
	rm -f $(OBJ) libsoftctl.o libsoftctl.a libsoftctl.so loop_example bench_step build.flags

.PHONY: all clean FORCE
