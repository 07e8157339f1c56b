//! Starting BPM from an earlier network: the carry-over of its weights
//! into a new set's inputs and scaling.

use super::{BpmError, Weights};
use vtp_proto::Network;

/// Where BPM starts instead of random weights: a network trained earlier,
/// and how this set's inputs map onto the inputs it was trained on, as
/// `earlier_input = map . input + offset`. A retrain after one more
/// demonstration starts from the model of the ones before: its factor
/// scores are in another PCA basis, which `map` rotates into.
#[derive(Clone, Copy, Debug)]
pub struct WarmStart<'a> {
    /// The earlier network, with its scaling.
    pub network: &'a Network,
    /// `earlier inputs x inputs`, row-major.
    pub input_map: &'a [f32],
    /// `earlier inputs` values.
    pub input_offset: &'a [f32],
}

/// `warm`'s network as weights on this set's standardised problem: with
/// `x = z / scale + mean` (new scaling) and `x_earlier = A x + c`, the
/// earlier first layer `W (S_e (x_earlier - m_e)) + b` becomes
/// `W S_e A S^-1 z + W S_e (A m + c - m_e) + b`; the output layer is
/// rescaled from the earlier target scaling to this one. In f64.
pub(super) fn carried_over(
    warm: &WarmStart<'_>,
    hidden: usize,
    outputs: usize,
    (input_mean, input_scale): (&[f32], &[f32]),
    (target_mean, target_scale): (&[f32], &[f32]),
) -> Result<Weights, BpmError> {
    let network = warm.network;
    let inputs = input_mean.len();
    let earlier = network.inputs as usize;
    let shape_problem = [
        (network.hidden as usize != hidden, "its hidden units differ"),
        (network.outputs as usize != outputs, "its outputs differ"),
        (
            warm.input_map.len() != earlier * inputs,
            "the input map's size is not earlier inputs x inputs",
        ),
        (
            warm.input_offset.len() != earlier,
            "the input offset's size is not the earlier inputs",
        ),
        (
            network.hidden_weights.len() != hidden * earlier
                || network.output_weights.len() != outputs * hidden,
            "its weights do not match its widths",
        ),
    ];
    if let Some((_, what)) = shape_problem.iter().find(|(bad, _)| *bad) {
        return Err(BpmError::Params(format!(
            "the network to start from does not fit: {what}"
        )));
    }
    let mut weights = Weights::zeros(inputs, hidden, outputs);
    for unit in 0..hidden {
        let row = &network.hidden_weights[unit * earlier..(unit + 1) * earlier];
        // W S_e, per earlier input.
        let scaled: Vec<f64> = row
            .iter()
            .zip(&network.input_scale)
            .map(|(&w, &s)| w as f64 * s as f64)
            .collect();
        let mut bias = network.hidden_bias[unit] as f64;
        for i in 0..earlier {
            let map_row = &warm.input_map[i * inputs..(i + 1) * inputs];
            let mapped_mean: f64 = map_row
                .iter()
                .zip(input_mean)
                .map(|(&a, &m)| a as f64 * m as f64)
                .sum();
            bias += scaled[i]
                * (mapped_mean + warm.input_offset[i] as f64 - network.input_mean[i] as f64);
        }
        weights.hidden_bias[unit] = bias as f32;
        for j in 0..inputs {
            let through: f64 = (0..earlier)
                .map(|i| scaled[i] * warm.input_map[i * inputs + j] as f64)
                .sum();
            weights.input_hidden[j * hidden + unit] = (through / input_scale[j] as f64) as f32;
        }
    }
    for o in 0..outputs {
        let (deviation, inverse) = (network.output_scale[o] as f64, target_scale[o] as f64);
        for unit in 0..hidden {
            weights.hidden_output[o * hidden + unit] =
                (network.output_weights[o * hidden + unit] as f64 * deviation * inverse) as f32;
        }
        weights.output_bias[o] = ((network.output_bias[o] as f64 * deviation
            + network.output_mean[o] as f64
            - target_mean[o] as f64)
            * inverse) as f32;
    }
    if weights
        .slices_mut()
        .iter()
        .any(|values| values.iter().any(|v| !v.is_finite()))
    {
        return Err(BpmError::Params(
            "the network to start from carries over to non-finite weights".into(),
        ));
    }
    Ok(weights)
}
