/* Single-producer/single-consumer piece ring: see queue.h for the atomic-update rule. */
#include "queue.h"

#define RT_BARRIER() __asm__ __volatile__("" ::: "memory")

static rt_slot_t slots[RT_QUEUE_DEPTH];
static volatile uint8_t head; /* written by the producer only */
static volatile uint8_t tail; /* written by the consumer only */

rt_slot_t *rt_queue_back(void)
{
    uint8_t h = head;
    if ((uint8_t)(h - tail) >= RT_QUEUE_DEPTH) {
        return 0;
    }
    return &slots[h & (RT_QUEUE_DEPTH - 1)];
}

void rt_queue_commit(void)
{
    uint8_t h = head;
    if ((uint8_t)(h - tail) >= RT_QUEUE_DEPTH) {
        return; /* nothing was handed out */
    }
    RT_BARRIER(); /* the slot's contents are stored before the index that publishes them */
    head = (uint8_t)(h + 1u);
}

uint8_t rt_queue_used(void)
{
    return (uint8_t)(head - tail);
}

uint8_t rt_queue_free(void)
{
    return (uint8_t)(RT_QUEUE_DEPTH - (uint8_t)(head - tail));
}

rt_slot_t *rt_queue_front(void)
{
    uint8_t t = tail;
    if (head == t) {
        return 0;
    }
    RT_BARRIER();
    return &slots[t & (RT_QUEUE_DEPTH - 1)];
}

rt_slot_t *rt_queue_next(void)
{
    uint8_t t = tail;
    if ((uint8_t)(head - t) < 2u) {
        return 0;
    }
    RT_BARRIER();
    return &slots[(uint8_t)(t + 1u) & (RT_QUEUE_DEPTH - 1)];
}

void rt_queue_pop(void)
{
    uint8_t t = tail;
    if (head != t) {
        RT_BARRIER(); /* done with the slot before it is handed back */
        tail = (uint8_t)(t + 1u);
    }
}

rt_slot_t *rt_queue_advance(void)
{
    uint8_t t = tail;
    if ((uint8_t)(head - t) < 2u) {
        return 0;
    }
    RT_BARRIER(); /* done with the front slot before it is handed back */
    t = (uint8_t)(t + 1u);
    tail = t;
    return &slots[t & (RT_QUEUE_DEPTH - 1)];
}

void rt_queue_flush(void)
{
    RT_BARRIER();
    tail = head;
}
