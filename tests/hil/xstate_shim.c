/*
 * LD_PRELOAD shim for Debian bookworm's user-mode Linux (6.1) on hosts with a large XSAVE area.
 *
 * UML 6.1 restores a guest thread's FPU state with
 *     ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, {buf, FP_SIZE})
 * where FP_SIZE is fixed at build time (2696 bytes in the Debian build: x87/SSE/AVX/AVX-512/PKRU).
 * The host kernel only accepts a SETREGSET of exactly its full user XSAVE size. On a CPU with AMX
 * (Sapphire Rapids and later) that is 11008 bytes, so the call fails with EFAULT and the guest's
 * init dies at once ("userspace - ptrace set fp regs failed, errno = 14", then a kernel panic).
 * Upstream fixed this in 2024 by sizing the buffer at run time; bookworm's UML predates that.
 *
 * This shim pads such a call to the host size. The tail it adds holds only components that UML's
 * buffer cannot carry (on current CPUs the AMX tile state, which no guest process can own: the
 * UML guest kernel cannot grant ARCH_REQ_XCOMP_PERM), so the shim marks them as being in their
 * initial state by clearing their XSTATE_BV bits (offsets from CPUID leaf 0xD), which is exact. Every other ptrace call, and any
 * SETREGSET that already has the host size, passes through unchanged, so the shim is a no-op on
 * hosts that do not need it. PTRACE_GETREGSET with a short buffer is already fine: the host
 * kernel truncates it.
 *
 * Built on demand by tests/hil/uml.py with the host C compiler; only the UML host process loads
 * it (the guest's processes get a fresh environment from the guest kernel).
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <sys/uio.h>

#define SHIM_PTRACE_GETREGSET 0x4204
#define SHIM_PTRACE_SETREGSET 0x4205
#define SHIM_NT_X86_XSTATE 0x202
#define SHIM_XSTATE_BV_OFFSET 512

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace;
static size_t host_xstate_size;
static unsigned char *pad_buf;

/* CPUID leaf 0xd (size and offset of each XSAVE component), asked once per component:
 * CPUID traps to the hypervisor here (about 17 us), and this runs on every register write
 * of every guest syscall, so caching it makes UML's syscalls about 4x cheaper. */
static unsigned int comp_size[64], comp_offset[64];
static int comp_known[64];

static void component(unsigned int i, unsigned int *size, unsigned int *offset)
{
	if (!comp_known[i]) {
		unsigned int ecx, edx;

		if (!__get_cpuid_count(0xd, i, &comp_size[i], &comp_offset[i], &ecx, &edx))
			comp_size[i] = comp_offset[i] = 0;
		comp_known[i] = 1;
	}
	*size = comp_size[i];
	*offset = comp_offset[i];
}

/* Clear XSTATE_BV bits of user components that do not fit completely in the first len bytes. */
static uint64_t features_within(uint64_t bv, size_t len)
{
	for (unsigned int i = 2; i < 64; i++) {
		unsigned int size, offset;

		if (!(bv & (UINT64_C(1) << i)))
			continue;
		component(i, &size, &offset);
		if (!size && !offset)
			continue; /* unknown component: leave it as the kernel wrote it */
		if ((size_t)offset + size > len)
			bv &= ~(UINT64_C(1) << i);
	}
	return bv;
}

static size_t probe_host_xstate_size(pid_t pid)
{
	static unsigned char probe[1 << 16];
	struct iovec iov = {probe, sizeof(probe)};

	if (real_ptrace(SHIM_PTRACE_GETREGSET, pid, (void *)(uintptr_t)SHIM_NT_X86_XSTATE, &iov) != 0)
		return 0;
	return iov.iov_len;
}

long ptrace(int request, ...)
{
	va_list ap;
	pid_t pid;
	void *addr;
	void *data;

	va_start(ap, request);
	pid = va_arg(ap, pid_t);
	addr = va_arg(ap, void *);
	data = va_arg(ap, void *);
	va_end(ap);

	if (!real_ptrace)
		real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");

	if (request == SHIM_PTRACE_SETREGSET && (uintptr_t)addr == SHIM_NT_X86_XSTATE && data) {
		const struct iovec *iov = data;

		if (!host_xstate_size)
			host_xstate_size = probe_host_xstate_size(pid);
		if (host_xstate_size > iov->iov_len && iov->iov_len > SHIM_XSTATE_BV_OFFSET + 8) {
			if (!pad_buf)
				pad_buf = malloc(host_xstate_size);
			if (pad_buf) {
				struct iovec big = {pad_buf, host_xstate_size};
				uint64_t bv;

				memset(pad_buf, 0, host_xstate_size);
				memcpy(pad_buf, iov->iov_base, iov->iov_len);
				memcpy(&bv, pad_buf + SHIM_XSTATE_BV_OFFSET, sizeof(bv));
				bv = features_within(bv, iov->iov_len);
				memcpy(pad_buf + SHIM_XSTATE_BV_OFFSET, &bv, sizeof(bv));
				return real_ptrace(request, pid, addr, &big);
			}
		}
	}
	return real_ptrace(request, pid, addr, data);
}
