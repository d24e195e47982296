"""The AgileX PiPER arm: CAN protocol (`protocol`), host driver (`driver`), and the bus-side
follower that lets a simulated arm answer on a CAN bus like the real one (`follower`)."""
