#include "geofence.h"

int geofence_outside(const geofence_t *fence, vec3_t p)
{
    if (!fence->enabled) {
        return 0;
    }
    /* a NaN position compares false everywhere: it is not taken as outside (the adapter
     * accepts only finite positions) */
    return p.x < fence->min.x || p.x > fence->max.x || p.y < fence->min.y || p.y > fence->max.y
        || p.z > fence->max.z;
}
