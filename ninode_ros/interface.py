"""The ROS 2 interface of a session, named once: nodes, topics with their message types, services.

Every node, the session tool, the recorder, the reader, verification and analysis take these names from here, so a
rename is one line. Pure constants: this module imports nothing, and everything may import it (plant_sim included).
"""
PACKAGE = 'ninode_ros'

PLANT_NODE = 'plant'
CONTROLLER_NODE = 'ninode_controller'
RECORDER_NODE = 'recorder'
REPLAY_NODE = 'ninode_replay'
SESSION_NODES = (PLANT_NODE, CONTROLLER_NODE, RECORDER_NODE)

JOINT_STATES_TOPIC = '/joint_states'                            # plant -> controller: positions (and v, applied force)
CLOCK_TOPIC = '/clock'                                          # plant: simulation time
COMMANDS_TOPIC = f'/{CONTROLLER_NODE}/commands'                 # controller -> plant: one force per joint
CONTROLLER_STATE_TOPIC = f'/{CONTROLLER_NODE}/state'            # controller diagnostics: x2 after the tick
CONTROLLER_STORAGE_TOPIC = f'/{CONTROLLER_NODE}/storage'        # controller diagnostics: its storage H2
CONTROLLER_TICK_TIME_TOPIC = f'/{CONTROLLER_NODE}/tick_time'    # controller diagnostics: compute time of a tick
CONTROLLER_REPORT_TOPIC = f'/{CONTROLLER_NODE}/report'          # controller: how it runs (mode, h, z), JSON
PLANT_REPORT_TOPIC = f'/{PLANT_NODE}/description'               # plant: what it simulates (hash, eta, K), JSON
SET_PAUSE_SERVICE = f'/{PLANT_NODE}/set_pause'                  # std_srvs/SetBool: pause or run the simulation
MAX_QOS_DEPTH = 100_000     # the largest history depth a node accepts (qos_depth, queue_depth): 100x the default
MAX_REAL_TIME_FACTOR = 1e4  # the plant's largest real_time_factor, sim seconds per wall second (<= 0: no schedule)

TOPIC_TYPES = {
    JOINT_STATES_TOPIC: 'sensor_msgs/msg/JointState',
    CLOCK_TOPIC: 'rosgraph_msgs/msg/Clock',
    COMMANDS_TOPIC: 'std_msgs/msg/Float64MultiArray',
    CONTROLLER_STATE_TOPIC: 'std_msgs/msg/Float64MultiArray',
    CONTROLLER_STORAGE_TOPIC: 'std_msgs/msg/Float64',
    CONTROLLER_TICK_TIME_TOPIC: 'std_msgs/msg/Float64',
    PLANT_REPORT_TOPIC: 'std_msgs/msg/String',
    CONTROLLER_REPORT_TOPIC: 'std_msgs/msg/String',
}
SESSION_REPORT_TOPICS = (PLANT_REPORT_TOPIC, CONTROLLER_REPORT_TOPIC)   # JSON documents that carry a session_id
