/* Rates of the onboard loop (paper 3.3: estimation and control at 600 Hz). FW_RATE_HZ and
 * FW_HEARTBEAT_HZ come from microswarm/onboard.toml (generated onboard_gen.h). */
#ifndef FW_CONFIG_H
#define FW_CONFIG_H
#include "onboard_gen.h"

#define FW_DT (1.0f / (float)FW_RATE_HZ)   /* [s], one tick */

#endif
