/* Native stand-in for <util/atomic.h>: one thread, so a block is just a block. */
#ifndef ARMLOOP_NATIVE_UTIL_ATOMIC_H
#define ARMLOOP_NATIVE_UTIL_ATOMIC_H

#define ATOMIC_RESTORESTATE 0
#define ATOMIC_BLOCK(type) for (int native_atomic_once_ = ((void)(type), 1); native_atomic_once_; \
                                native_atomic_once_ = 0)

#endif
