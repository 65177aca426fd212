/* The piece queue: a single-producer/single-consumer ring shared with the ISR.
 *
 * Producer: the main loop (link layer) fills the slot rt_queue_back() returns and
 * publishes it with rt_queue_commit(). Consumer: the control ISR runs the slot at
 * rt_queue_front() in place and frees it with rt_queue_pop().
 *
 * Atomic-update rule: head is written only by the producer and tail only by the
 * consumer; each is one byte, so every read and write of it is atomic on the AVR,
 * and each side publishes its index only after its slot writes are complete (the
 * index is volatile and a compiler barrier orders the stores). The indices run modulo
 * twice the depth (0 .. 2*RT_QUEUE_DEPTH - 1), so a full ring (head - tail = depth) and
 * an empty one (head = tail) differ for any depth, a power of two or not: used and the
 * ring position come from one comparison and one subtraction each, no division.
 * The ISR never waits: an empty queue is an underrun, handled by safety.
 *
 * Spare: one slot more than the ring, outside it. A stop keeps the running (front) slot
 * by exchanging it with the spare (rt_queue_keep_front): the consumer changes which
 * slot a ring position holds only at the front, which is committed, so never the one
 * the producer fills (its position is past every committed one) -- the producer's
 * pointer from rt_queue_back() stays valid. */
#ifndef ARMLOOP_RUNTIME_QUEUE_H
#define ARMLOOP_RUNTIME_QUEUE_H

#include <stdint.h>

#include "armloop_model.h"
#include "armloop_runtime.h"
#include "pieces.h"

#if RT_QUEUE_DEPTH < 1 || RT_QUEUE_DEPTH > 127
#error "RT_QUEUE_DEPTH must be between 1 and 127 (the indices run to twice it in a byte)"
#endif

/* RT_PIECE_LAST: armloop_protocol.h */
#include "armloop_protocol.h"

typedef struct {
    pieces_fd_t joint[ARMLOOP_N_JOINTS]; /* evaluated in place by the ISR */
    uint32_t start_tick;                 /* trajectory tick of the first output */
    uint16_t ticks;                      /* outputs, >= 1 */
    uint8_t flags;                       /* RT_PIECE_LAST */
} rt_slot_t;

/* Producer side (main loop). */
rt_slot_t *rt_queue_back(void); /* the free slot to fill, or 0 when full */
void rt_queue_commit(void);     /* publish the slot rt_queue_back() returned */
uint8_t rt_queue_free(void);    /* free slots (credits) */

/* Both sides. */
uint8_t rt_queue_used(void);

/* Consumer side (ISR only). */
rt_slot_t *rt_queue_front(void); /* the oldest committed slot, or 0 when empty */
rt_slot_t *rt_queue_next(void);  /* the committed slot after the front, or 0 */
void rt_queue_pop(void);         /* free the front slot */
/* With a committed slot after the front: free the front, return the new front; else 0
 * and nothing freed (rt_queue_next, then rt_queue_pop). */
rt_slot_t *rt_queue_advance(void);
void rt_queue_flush(void);       /* free every committed slot */
/* The slot outside the ring (the STOP pieces' storage; consumer only). */
rt_slot_t *rt_queue_spare(void);
/* Flush, but keep the front slot's contents: it leaves the ring as the new spare (its
 * pieces evaluated on in place, no copy), the old spare taking its place, free. Returns
 * the new spare, or 0 and only flushes when the queue is empty. */
rt_slot_t *rt_queue_keep_front(void);

#endif
