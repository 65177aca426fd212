/* Single-producer/single-consumer piece ring: see queue.h for the atomic-update rule. */
#include "queue.h"

#define RT_BARRIER() __asm__ __volatile__("" ::: "memory")

/* The ring's RT_QUEUE_DEPTH slots and the spare, outside the ring: ring position k holds
 * slots[place[k] ^ k], the spare is slots[spare_x ^ RT_QUEUE_DEPTH] (zero-initialised:
 * position k holds slots[k], the spare is the last). Only the consumer changes them,
 * and only at a position that holds no committed slot and is not the producer's. */
static rt_slot_t slots[RT_QUEUE_DEPTH + 1];
static uint8_t place[RT_QUEUE_DEPTH];
static uint8_t spare_x;
static volatile uint8_t head; /* written by the producer only */
static volatile uint8_t tail; /* written by the consumer only */

#define RT_INDEX_SPAN ((uint8_t)(2u * RT_QUEUE_DEPTH))

/* The index after i (modulo twice the depth). */
static inline uint8_t next_index(uint8_t i)
{
    i = (uint8_t)(i + 1u);
    return i == RT_INDEX_SPAN ? 0u : i;
}

/* Committed slots from tail t to head h. */
static inline uint8_t span(uint8_t h, uint8_t t)
{
    return h >= t ? (uint8_t)(h - t) : (uint8_t)(h + RT_INDEX_SPAN - t);
}

/* The ring position of index i. */
static inline uint8_t position(uint8_t i)
{
    return i >= RT_QUEUE_DEPTH ? (uint8_t)(i - RT_QUEUE_DEPTH) : i;
}

static inline rt_slot_t *at(uint8_t i)
{
    uint8_t k = position(i);
    return &slots[(uint8_t)(place[k] ^ k)];
}

rt_slot_t *rt_queue_back(void)
{
    uint8_t h = head;
    if (span(h, tail) >= RT_QUEUE_DEPTH) {
        return 0;
    }
    RT_BARRIER(); /* which slot the position holds is read after the tail that frees it */
    return at(h);
}

void rt_queue_commit(void)
{
    uint8_t h = head;
    if (span(h, tail) >= RT_QUEUE_DEPTH) {
        return; /* nothing was handed out */
    }
    RT_BARRIER(); /* the slot's contents are stored before the index that publishes them */
    head = next_index(h);
}

uint8_t rt_queue_used(void)
{
    return span(head, tail);
}

uint8_t rt_queue_free(void)
{
    return (uint8_t)(RT_QUEUE_DEPTH - span(head, tail));
}

rt_slot_t *rt_queue_front(void)
{
    uint8_t t = tail;
    if (head == t) {
        return 0;
    }
    RT_BARRIER();
    return at(t);
}

rt_slot_t *rt_queue_next(void)
{
    uint8_t t = tail;
    if (span(head, t) < 2u) {
        return 0;
    }
    RT_BARRIER();
    return at(next_index(t));
}

void rt_queue_pop(void)
{
    uint8_t t = tail;
    if (head != t) {
        RT_BARRIER(); /* done with the slot before it is handed back */
        tail = next_index(t);
    }
}

rt_slot_t *rt_queue_advance(void)
{
    uint8_t t = tail;
    if (span(head, t) < 2u) {
        return 0;
    }
    RT_BARRIER(); /* done with the front slot before it is handed back */
    t = next_index(t);
    tail = t;
    return at(t);
}

void rt_queue_flush(void)
{
    RT_BARRIER();
    tail = head;
}

rt_slot_t *rt_queue_spare(void)
{
    return &slots[(uint8_t)(spare_x ^ RT_QUEUE_DEPTH)];
}

rt_slot_t *rt_queue_keep_front(void)
{
    uint8_t t = tail, k, s;
    if (head == t) {
        return 0;
    }
    k = position(t);
    s = (uint8_t)(spare_x ^ RT_QUEUE_DEPTH); /* the spare takes the front's place */
    spare_x = (uint8_t)(place[k] ^ k ^ RT_QUEUE_DEPTH);
    place[k] = (uint8_t)(s ^ k);
    RT_BARRIER(); /* the front is out of the ring before its place is handed back */
    tail = head;
    return rt_queue_spare();
}
