# Marks in the cycle stream, published by the trajectory node on cycle_events; splits bags into cycles.

uint8 RUN_START = 0
uint8 CYCLE_START = 1
uint8 CYCLE_END = 2
uint8 RUN_END = 3

std_msgs/Header header      # stamp: the time of the event on the trajectory's clock
uint8 event
uint32 cycle_index
float64 planned_duration    # s, of the cycle (CYCLE_START) or of the run (RUN_START)
ErrorCode code              # RUN_END: how the run ended
